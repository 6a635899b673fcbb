"""The study design: which pairs (a generated layout against the ground truth of its set) are
compared, in which HIT, in which order and on which side; written as ``study/manifest.csv``, one row
per comparison, which the pages, the readers and the analysis all work from.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from evalkit.errors import EvalkitError, InputError
from evalkit.io import atomic_write
from evalkit.run import GROUND_TRUTH, RunFolder, choose_study_sets, layout_id

DEFAULT_SENTINELS = 2
MANIFEST_COLUMNS = ("hit_id", "cid", "position", "pair_id", "set_id", "method", "left", "right", "gt_side",
                    "repetition", "sentinel")  # fmt: skip


@dataclass(frozen=True)
class StudySet:
    set_id: str
    floor_plan_id: str
    variation: int
    kept: bool


@dataclass(frozen=True)
class Pair:
    """A generated layout (``method``) against the ground truth of its set; ``pair_id`` is the
    generated layout's id, which is unique because each layout is compared with one ground truth."""

    pair_id: str
    set_id: str
    method: str
    generated: str
    ground_truth: str
    sentinel: bool = False


@dataclass(frozen=True)
class Comparison:
    """One row of ``manifest.csv``: one showing of a pair at one position of one HIT."""

    hit_id: str
    cid: str
    position: int
    pair_id: str
    set_id: str
    method: str
    left: str
    right: str
    gt_side: str
    repetition: int
    sentinel: int

    @property
    def generated(self) -> str:
        return self.right if self.gt_side == "A" else self.left


@dataclass(frozen=True)
class Design:
    comparisons: list[Comparison]
    sets: list[str]
    methods: list[str]
    workers: int
    sentinels: int = 0  # per HIT

    @property
    def hit_ids(self) -> list[str]:
        return list(dict.fromkeys(c.hit_id for c in self.comparisons))

    def hit(self, hit_id: str) -> list[Comparison]:
        return [c for c in self.comparisons if c.hit_id == hit_id]


# ----------------------------------------------------------------------------------------------
# Inputs


def utf8_text(path: Path) -> str:
    """A text input's content: UTF-8, a leading byte-order mark dropped (as every study reader
    does); anything else is one error naming the line of the first byte that is not UTF-8."""
    data = Path(path).read_bytes()
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise InputError(path, line, None, f"not UTF-8 text (byte 0x{data[exc.start]:02x})") from None


def control_character(text: str) -> str | None:
    """The first control character in ``text`` as a name such as ``NUL`` or ``U+001B``, else ``None``."""
    for ch in text:
        if ord(ch) < 0x20 or 0x7F <= ord(ch) < 0xA0:
            return "NUL" if ch == "\0" else f"U+{ord(ch):04X}"
    return None


def read_sets_csv(path: Path) -> list[StudySet]:
    """``sets.csv``: every set with ``set_id, floor_plan_id, variation, kept``; bad rows name their line."""
    path = Path(path)
    if not path.is_file():
        raise EvalkitError(f"{path}: no such file")
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        need = ("set_id", "floor_plan_id", "variation", "kept")
        missing = [c for c in need if c not in (reader.fieldnames or [])]
        if missing:
            raise InputError(path, 1, None, f"missing columns {', '.join(missing)}")
        out: list[StudySet] = []
        seen: set[str] = set()
        for row in reader:
            line = reader.line_num
            try:
                variation = int(row["variation"])
            except (TypeError, ValueError):
                msg = f"expected a whole number, got {row['variation']!r}"
                raise InputError(path, line, "variation", msg) from None
            kept_text = (row["kept"] or "").strip().lower()
            if kept_text not in ("1", "0", "true", "false"):
                raise InputError(path, line, "kept", f"expected 1 or 0, got {row['kept']!r}")
            sid, fp = row["set_id"] or "", row["floor_plan_id"] or ""
            if not sid or not fp:
                raise InputError(path, line, "set_id" if not sid else "floor_plan_id", "empty")
            if sid in seen:
                raise InputError(path, line, "set_id", f"{sid!r} listed twice")
            seen.add(sid)
            out.append(StudySet(sid, fp, variation, kept_text in ("1", "true")))
    return out


def study_methods(run: RunFolder, methods: Sequence[str] | None, sentinel_source: str) -> list[str]:
    """The compared methods: the configured ones (each must have layouts), or every source but
    ground truth and the sentinel source."""
    sources = run.sources()
    if GROUND_TRUTH not in sources:
        raise EvalkitError(f"{run.layouts_dir}: no {GROUND_TRUTH} layouts; run `evalkit generate {run.root}` first")
    if methods is None:
        chosen = [s for s in sources if s not in (GROUND_TRUTH, sentinel_source)]
        if not chosen:
            raise EvalkitError(f"{run.layouts_dir}: no generated sources to compare with {GROUND_TRUTH}")
        return chosen
    for m in methods:
        if m == GROUND_TRUTH:
            raise EvalkitError(f"{run.config_path}: [study] methods: {GROUND_TRUTH} is what methods are compared with")
        if m not in sources:
            raise EvalkitError(f"{run.config_path}: [study] methods: no layouts for {m!r} in {run.layouts_dir} "
                               f"(sources: {', '.join(sources)})")  # fmt: skip
    return list(methods)


# ----------------------------------------------------------------------------------------------
# Ordering


def order_without_repeats(counts: dict[Hashable, int], rng: np.random.Generator) -> list[Hashable]:
    """A random sequence holding each key ``counts[key]`` times with no key twice in a row.

    Each step draws among the keys whose choice still leaves a feasible remainder (weighted by how
    many showings each has left, so the sequence is well mixed). A remainder of ``n`` items with
    largest count ``m`` can be arranged iff ``m <= ceil(n / 2)``, and when ``n`` is odd and
    ``m = (n + 1) / 2`` it must start with that key (so that key may not be the previous one).
    """
    left = {k: c for k, c in counts.items() if c > 0}
    total = sum(left.values())
    if left and max(left.values()) > (total + 1) // 2:
        raise ValueError(f"cannot order {total} showings without repeats: one item has {max(left.values())}")

    def feasible(prev: Hashable, n: int) -> bool:
        if n == 0:
            return True
        m = max(left.values())
        if m > (n + 1) // 2:
            return False
        return not (n % 2 == 1 and m == (n + 1) // 2 and left.get(prev, 0) == m)

    keys = list(left)
    out: list[Hashable] = []
    prev: Hashable = object()
    while total:
        options, weights = [], []
        for k in keys:
            c = left[k]
            if c == 0 or k == prev:
                continue
            left[k] = c - 1
            ok = feasible(k, total - 1)
            left[k] = c
            if ok:
                options.append(k)
                weights.append(c)
        w = np.asarray(weights, dtype=float)
        k = options[int(rng.choice(len(options), p=w / w.sum()))]
        left[k] -= 1
        total -= 1
        out.append(k)
        prev = k
    return out


def balanced_sides(n: int, rng: np.random.Generator) -> list[str]:
    """``n`` ground-truth sides, as close to half A / half B as possible, in random order."""
    n_a = n // 2 + (int(rng.integers(2)) if n % 2 else 0)
    sides = ["A"] * n_a + ["B"] * (n - n_a)
    rng.shuffle(sides)
    return sides


# ----------------------------------------------------------------------------------------------
# The design


def make_pairs(sets: Sequence[StudySet], methods: Sequence[str]) -> list[Pair]:
    pairs = []
    for s in sets:
        gt = layout_id(s.floor_plan_id, GROUND_TRUTH, s.variation)
        for m in methods:
            gen = layout_id(s.floor_plan_id, m, s.variation)
            pairs.append(Pair(gen, s.set_id, m, gen, gt))
    return pairs


def build_design(run: RunFolder, cfg) -> Design:
    """The design for a run (no files written). ``cfg`` is a :class:`study.config.StudyConfig`."""
    all_sets = read_sets_csv(run.require(run.sets_csv, "filter"))
    kept = [s for s in all_sets if s.kept]
    if not kept:
        raise EvalkitError(f"{run.sets_csv}: no kept sets to build a study from")
    chosen_ids = choose_study_sets([s.set_id for s in kept], cfg.sets, cfg.seed)
    by_id = {s.set_id: s for s in kept}
    chosen = [by_id[i] for i in chosen_ids]
    methods = study_methods(run, cfg.methods, cfg.sentinel_source)
    if cfg.sentinels is None:  # unset: sentinels when the run has the layouts for them
        cfg = replace(cfg, sentinels=DEFAULT_SENTINELS if cfg.sentinel_source in run.sources() else 0)
    if cfg.sentinels and cfg.sentinel_source not in run.sources():
        raise EvalkitError(f"{run.config_path}: [study] sentinels: no layouts for sentinel_source "
                           f"{cfg.sentinel_source!r} in {run.layouts_dir} "
                           "(set sentinels = 0 or generate it)")  # fmt: skip
    if cfg.sentinels and cfg.sentinel_source in methods:
        raise EvalkitError(f"{run.config_path}: [study] methods: {cfg.sentinel_source!r} is the sentinel source")
    return design_from_pairs(make_pairs(chosen, methods), chosen, cfg, methods=methods)


def design_from_pairs(pairs: Sequence[Pair], sets: Sequence[StudySet], cfg, *, methods: Sequence[str]) -> Design:
    """Deal ``pairs`` into HITs and order each HIT (seeded by ``cfg.seed``).

    HITs get ``pairs_per_hit`` pairs (sizes differing by at most one); a HIT shows each of its pairs
    ``repetitions`` times, left/right balanced and shuffled per showing, never the same pair twice in
    a row, plus ``sentinels`` comparisons of a set's ground truth against the sentinel source; every
    HIT is done by ``workers`` different workers, so each pair gets W workers x R showings."""
    rng = np.random.default_rng([cfg.seed, 0x57D7])  # its own stream: the set choice uses cfg.seed
    order = rng.permutation(len(pairs))
    n_hits = max(1, math.ceil(len(pairs) / cfg.pairs_per_hit))
    groups = np.array_split(order, n_hits)  # sizes differ by at most one
    width = max(3, len(str(n_hits)))
    rows: list[Comparison] = []
    for h, group in enumerate(groups):
        hit_id = f"hit-{h + 1:0{width}d}"
        hit_pairs = [pairs[i] for i in group]
        counts: dict[Hashable, int] = {("pair", i): cfg.repetitions for i in range(len(hit_pairs))}
        sentinel_pairs = _sentinels(sets, cfg, rng)
        counts.update({("sentinel", j): 1 for j in range(len(sentinel_pairs))})
        try:
            sequence = order_without_repeats(counts, rng)
        except ValueError:
            raise EvalkitError(f"[study] a HIT of {len(hit_pairs)} pair(s) x {cfg.repetitions} showings "
                               f"and {len(sentinel_pairs)} sentinel(s) cannot avoid showing a pair twice in a row; "
                               f"raise pairs_per_hit or sentinels") from None  # fmt: skip
        sides = {i: balanced_sides(cfg.repetitions, rng) for i in range(len(hit_pairs))}
        seen: dict[int, int] = {}
        for pos, (kind, i) in enumerate(sequence, start=1):
            if kind == "pair":
                pair = hit_pairs[i]
                rep = seen.get(i, 0)
                seen[i] = rep + 1
                side = sides[i][rep]
            else:
                pair, rep, side = sentinel_pairs[i], 0, "A" if rng.random() < 0.5 else "B"
            left, right = (pair.ground_truth, pair.generated) if side == "A" else (pair.generated, pair.ground_truth)
            rows.append(Comparison(hit_id, f"{hit_id}-{pos:02d}", pos, pair.pair_id, pair.set_id, pair.method,
                                   left, right, side, rep + 1, int(pair.sentinel)))  # fmt: skip
    return Design(rows, [s.set_id for s in sets], list(methods), cfg.workers, cfg.sentinels or 0)


def _sentinels(sets: Sequence[StudySet], cfg, rng: np.random.Generator) -> list[Pair]:
    if not cfg.sentinels:
        return []
    picks = rng.choice(len(sets), size=cfg.sentinels, replace=cfg.sentinels > len(sets))
    out = []
    for i in picks:
        s = sets[int(i)]
        gen = layout_id(s.floor_plan_id, cfg.sentinel_source, s.variation)
        gt = layout_id(s.floor_plan_id, GROUND_TRUTH, s.variation)
        out.append(Pair(gen, s.set_id, cfg.sentinel_source, gen, gt, sentinel=True))
    return out


# ----------------------------------------------------------------------------------------------
# manifest.csv


def write_manifest(path: Path, comparisons: Sequence[Comparison]) -> Path:
    with atomic_write(path) as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(MANIFEST_COLUMNS)
        for c in comparisons:
            w.writerow([getattr(c, k) for k in MANIFEST_COLUMNS])
    return Path(path)


def read_manifest(path: Path) -> list[Comparison]:
    """``manifest.csv``, checked: columns, positions, sides, flags, unique comparison ids."""
    path = Path(path)
    if not path.is_file():
        raise EvalkitError(f"{path}: no such file (written by `evalkit study build`)")
    out: list[Comparison] = []
    reader = csv.DictReader(io.StringIO(utf8_text(path), newline=""))
    try:
        missing = [c for c in MANIFEST_COLUMNS if c not in (reader.fieldnames or [])]
    except csv.Error as exc:
        raise InputError(path, 1, None, f"not CSV ({exc})") from None
    if missing:
        raise InputError(path, 1, None, f"missing columns {', '.join(missing)}")
    seen: set[str] = set()
    pairs: dict[str, tuple[str, str, int]] = {}  # pair_id -> (method, set_id, line)
    while True:
        try:
            row = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            raise InputError(path, reader.line_num, None, f"not CSV ({exc})") from None
        line = reader.line_num
        values: dict = {}
        for f in fields(Comparison):
            text = row.get(f.name)
            if text is None or text == "":
                raise InputError(path, line, f.name, "empty")
            bad = control_character(text)
            if bad:
                raise InputError(path, line, f.name, f"holds the control character {bad}")
            if f.name in ("position", "repetition", "sentinel"):
                if not (text.isascii() and text.isdigit() and len(text) <= 6):
                    raise InputError(path, line, f.name, f"expected a whole number, got {text[:40]!r}")
                values[f.name] = int(text)
            else:
                values[f.name] = text
        if values["gt_side"] not in ("A", "B"):
            raise InputError(path, line, "gt_side", f"expected A or B, got {values['gt_side']!r}")
        if values["sentinel"] not in (0, 1):
            raise InputError(path, line, "sentinel", f"expected 0 or 1, got {values['sentinel']}")
        if values["cid"] in seen:
            raise InputError(path, line, "cid", f"{values['cid']!r} listed twice")
        if values["left"] == values["right"]:
            raise InputError(path, line, "right", f"compares {values['left']!r} with itself")
        seen.add(values["cid"])
        pid, method, sid = values["pair_id"], values["method"], values["set_id"]
        if pid in pairs and pairs[pid][:2] != (method, sid):
            m0, s0, l0 = pairs[pid]
            what = ("method", f"under {m0!r} on line {l0} and {method!r} here") if m0 != method else (
                "set_id", f"in set {s0!r} on line {l0} and {sid!r} here")  # fmt: skip
            raise InputError(path, line, what[0], f"pair {pid!r} is compared {what[1]}")
        pairs.setdefault(pid, (method, sid, line))
        out.append(Comparison(**values))
    if not out:
        raise InputError(path, None, None, "no comparisons")
    return out


def file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()

