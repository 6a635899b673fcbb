"""Scene classification accuracy (:mod:`evalkit.metrics.classifier`): can a classifier tell a
source's top-down images from real rooms'? 50 % means it cannot.

The real class is the ground truth and, as ATISS's protocol has it, the data set's training split
(the classifier needs many distinct real rooms to learn from: with a run's few floor plans alone it
learns nothing), up to as many real images as generated ones. The classifiers train in processes of
their own from the start (``prepare``), beside the other metrics' work; each result is saved to
``metrics/sca/<source>.json`` as soon as it is trained and kept while its inputs are the same.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time

import numpy as np

from evalkit.config import Key
from evalkit.io import atomic_write
from evalkit.metrics import base, topdown
from evalkit.metrics.base import Metric
from evalkit.metrics.context import RESAMPLED, floor_plan, spread_subset
from evalkit.run import GROUND_TRUTH, safe_name

BACKBONES = ("cnn", "alexnet")


def _method(o) -> str:
    return "small CNN from scratch" if o.sca_backbone == "cnn" else "AlexNet (ImageNet weights) fine-tuned"


class SCA(Metric):
    name = "sca"
    label = "scene classification accuracy"
    better = "target"
    target = 0.5
    reference = 0.5
    figure = "sca"
    describe = ("SCA, the balanced test accuracy of a classifier telling a source's top-down images from real rooms' "
                "over folds split by floor plan (50 % = indistinguishable)")  # fmt: skip
    options = {
        "sca_layouts": Key(int, 300, minimum=4,
                           help="layouts per source for scene classification (of `layouts`, spread over the floor "
                                "plans): the classifiers' cost"),  # fmt: skip
        "sca_folds": Key(int, 5, minimum=2, help="scene-classification folds, split by floor plan"),
        "sca_image_size": Key(int, None, minimum=16,
                              help="side of the images the scene classifier sees (default: the backbone's, 32 for the "
                                   "small CNN, 256 for AlexNet as ATISS)"),  # fmt: skip
        "sca_epochs": Key(int, None, minimum=1,
                          help="training epochs of the scene classifier (default: the backbone's, 8 for the small "
                               "CNN, 10 for AlexNet as ATISS)"),  # fmt: skip
        "sca_backbone": Key(str, "cnn", choices=BACKBONES,
                            help="'cnn': a small CNN trained from scratch; 'alexnet': ATISS's classifier, an "
                                 "ImageNet AlexNet fine-tuned (needs sca_weights)"),  # fmt: skip
        "sca_weights": Key(str, None, help="torchvision's ImageNet AlexNet weights file (alexnet-owt-7be5be79.pth), "
                                           "which the user has; nothing is downloaded"),  # fmt: skip
    }


    def __init__(self):
        self.jobs: _Classifiers | None = None
        self.pending: tuple[list[dict], dict, list[str]] | None = None

    @classmethod
    def check_options(cls, values) -> tuple[str, str] | None:
        if values["sca_backbone"] == "alexnet" and not values["sca_weights"]:
            return "sca_weights", ("sca_backbone = \"alexnet\" needs sca_weights = PATH to torchvision's ImageNet "
                                   "AlexNet weights (alexnet-owt-7be5be79.pth); nothing is downloaded")  # fmt: skip
        return None

    def prepare(self, ctx):
        self.pending, self.jobs = _start(ctx)

    def compute(self, ctx):
        t0 = time.perf_counter()
        rows, results, order = self.pending
        for s, key, _, n_real, r, seconds in self.jobs.results():  # each written as it was trained
            results[s] = _result(key, n_real, r)
            ctx.say(f"sca {s}: {r.accuracy:.3f} over {len(r.folds)} folds ({r.n} generated, {n_real} real images) "
                    f"in {seconds:.1f} s")  # fmt: skip
        rows = list(rows)
        for s, result in results.items():
            if result is None:  # too few floor plans: its NaN row is in already
                continue
            rows.append(base.row(s, self.name, result["accuracy"], result["low"], result["high"], result["n"],
                                 method=_method(ctx.options), interval="80% t over folds"))  # fmt: skip
        index = {s: i for i, s in enumerate(order)}
        rows.sort(key=lambda r: index[r["source"]])
        ctx.timing("sca beyond the rest", time.perf_counter() - t0)
        return rows + _atiss_rows(ctx)

    def close(self):
        if self.jobs is not None:
            self.jobs.close()


def _atiss_rows(ctx) -> list[dict]:
    """ATISS's protocol: its own split of images and runs (:func:`evalkit.metrics.classifier.atiss_sca`)."""
    o = ctx.options
    if o.protocol != "atiss":
        return []
    from evalkit.metrics import classifier

    w = ctx.window()
    real_lays = ctx.atiss_real()
    test = topdown.colorize(ctx.draw(GROUND_TRUTH, real_lays, window=w)[0])
    rows = []
    for s in ctx.generated():
        lays = spread_subset(ctx.layouts[s], o.sca_layouts, o.seed)
        gen = topdown.colorize(ctx.draw(s, lays, window=w)[0])
        # ATISS trains on the train + val rooms' images and tests on the test rooms' (the ground truth
        # here); without a training split, the ground truth is halved as the generated images are
        train_lays = ctx.training(len(gen) // 2)
        real = test if not train_lays else (topdown.colorize(ctx.draw(RESAMPLED, train_lays, window=w)[0]), test)
        accs = np.asarray(classifier.atiss_sca(gen, real, runs=o.atiss_runs, backbone=o.sca_backbone,
                                               weights=o.sca_weights, seed=o.seed, epochs=o.sca_epochs,
                                               image_size=o.sca_image_size), dtype=float)  # fmt: skip
        m, sd = float(accs.mean()), float(accs.std())
        rows.append(base.row(s, "sca", m, m - sd, m + sd, len(gen), protocol="atiss", method=_method(o),
                             interval=f"mean ± sd over {len(accs)} runs"))  # fmt: skip
    return rows


def _result(key: str, n_real: int, r) -> dict:
    """One source's SCA result as ``sca/<source>.json`` holds it."""
    return {"key": key, "accuracy": r.accuracy, "low": r.low, "high": r.high, "folds": r.folds, "n": r.n,
            "real": n_real}  # fmt: skip


def _save(head: tuple, r) -> None:
    """Write the result ``r`` of the classifier ``head`` (``(source, key, saved, n_real)``)."""
    _, key, saved, n_real = head
    with atomic_write(saved) as fh:
        json.dump(_result(key, n_real, r), fh, indent=2)


def _start(ctx):
    """Draw each source's SCA images and hand its classifier to :class:`_Classifiers` (a saved
    result with the same inputs is kept instead)."""
    from evalkit.metrics import classifier

    o = ctx.options
    gt_by_fp = {floor_plan(x): x for x in ctx.layouts[GROUND_TRUTH]}
    subs = {s: [x for x in spread_subset(ctx.layouts[s], o.sca_layouts, o.seed) if floor_plan(x) in gt_by_fp]
            for s in ctx.generated()}  # fmt: skip
    most = max((len(v) for v in subs.values()), default=0)
    extra = ctx.training(most - len(gt_by_fp))
    rows: list[dict] = []
    jobs = _Classifiers(o, len(subs))  # classifiers to train, each started once its images are drawn
    results: dict[str, dict | None] = {}
    for s, sub in subs.items():
        if len({floor_plan(x) for x in sub}) < o.sca_folds:  # fewer floor plans than folds: no split
            rows.append(base.row(s, "sca", math.nan, math.nan, math.nan, len(sub), method=_method(o)))
            continue
        index, hashes = ctx.draw(s, sub)
        if extra is None:  # no other real rooms: the ground truth of each set, as often
            real = [gt_by_fp[floor_plan(x)] for x in sub]
        else:  # the ground truth of these floor plans once, and training rooms up to as many
            real = list({floor_plan(x): gt_by_fp[floor_plan(x)] for x in sub}.values())
            real += extra[: max(0, len(sub) - len(real))]
        ours = list({x.id: x for x in real if floor_plan(x) in gt_by_fp}.values())
        more = list({x.id: x for x in real if floor_plan(x) not in gt_by_fp}.values())
        unique = ours + more
        where = {x.id: i for i, x in enumerate(unique)}
        parts = [ctx.draw(GROUND_TRUTH, ours), ctx.draw(RESAMPLED, more)]
        gt_index = np.concatenate([p[0] for p in parts])
        gt_hashes = parts[0][1] + parts[1][1]
        real_index = gt_index[[where[x.id] for x in real]]
        real_hashes = [gt_hashes[where[x.id]] for x in real]
        inputs = [hashes, real_hashes, o.sca_folds, o.sca_epochs, o.sca_image_size, o.seed, classifier.VERSION]
        if o.sca_backbone != "cnn":
            inputs += [o.sca_backbone, _file_key(o.sca_weights)]
        key = hashlib.sha256(json.dumps(inputs).encode()).hexdigest()
        saved = ctx.folder / "sca" / f"{safe_name(s)}.json"
        result = None
        if saved.exists():
            data = json.loads(saved.read_text())
            if data.get("key") == key:
                result = data
        if result is None:
            jobs.submit((s, key, saved, len(real)), (topdown.colorize(index), [floor_plan(x) for x in sub],
                                                     topdown.colorize(real_index), [floor_plan(x) for x in real]))
        results[s] = result
    return (rows, results, list(subs)), jobs


def _file_key(path: str | None) -> str:
    if not path:
        return ""
    st = os.stat(path)
    return f"{os.path.abspath(path)}:{st.st_size}:{st.st_mtime_ns}"


def _one_classifier(args: tuple, opts):
    from evalkit.metrics import classifier

    t0 = time.perf_counter()
    r = classifier.scene_classification_accuracy(*args, folds=opts.sca_folds, epochs=opts.sca_epochs,
                                                 image_size=opts.sca_image_size, seed=opts.seed,
                                                 backbone=opts.sca_backbone, weights=opts.sca_weights)  # fmt: skip
    return r, time.perf_counter() - t0


class _Classifiers:
    """The sources' classifiers, trained as they are handed in: ``submit`` them, then ``results``
    gives ``(source, key, saved, n_real, result, seconds)`` for each, in the order handed in.

    Each trains on one thread (the same sums in the same order on every machine), so on the CPU
    two of them train at once, one per core, in spawned processes, starting while the next
    source's images are drawn; the results are those of one after another. On the GPU, or on one
    core, they train here in turn. Each result is written to its ``saved`` file as soon as it is
    trained."""

    def __init__(self, opts, most: int):
        from evalkit.metrics import classifier

        self.opts = opts
        self.workers = min(os.cpu_count() or 1, 2, most) if classifier.device().type == "cpu" else 1
        self.pool = None
        self.items: list[tuple] = []  # (head, future or args)

    def submit(self, head: tuple, args: tuple) -> None:
        if self.workers > 1:
            if self.pool is None:
                from evalkit.executor import process_pool

                self.pool = process_pool(self.workers)
            future = self.pool.submit(_one_classifier, args, self.opts)

            def keep(f, head=head):  # saved the moment it is trained: a run killed later keeps it
                if not f.cancelled() and f.exception() is None:
                    _save(head, f.result()[0])

            future.add_done_callback(keep)
            self.items.append((head, future))
        else:
            self.items.append((head, args))

    def results(self):
        try:
            for head, job in self.items:
                if self.pool is not None:
                    yield (*head, *job.result())
                else:
                    r, seconds = _one_classifier(job, self.opts)
                    _save(head, r)
                    yield (*head, r, seconds)
        finally:
            self.close()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)
            self.pool = None


def train_classifiers(todo: list, opts):
    """Train ``todo``'s classifiers (``(source, key, saved, n_real, inputs)``): see :class:`_Classifiers`."""
    jobs = _Classifiers(opts, len(todo))
    for t in todo:
        jobs.submit(t[:4], t[4])
    yield from jobs.results()
