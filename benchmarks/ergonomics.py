"""Ergonomic scoring throughput: 10,000 synthetic bedrooms scored in batches, against the same
layouts scored one at a time through the same code, measured side by side in one run; then
`evalkit score FILE` end to end on the same layouts written to a file, against the reader and
writer it had before (the per-record reader, one record dict per layout, pandas' CSV writer), each
command's start-up measured on a one-layout file and subtracted (the median over rounds), and where
the time goes; with `--against CHECKOUT`, that checkout's `evalkit score` runs side by side too.

    .venv/bin/python benchmarks/ergonomics.py [--rooms 10000] [--batch-size 2048] [--single 500]
                                              [--against ../evalkit-before]

Targets (2 CPU cores): at least 10,000 layouts/s batched; `evalkit score FILE` at least 20,000
layouts/s, start-up excluded.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from evalkit import collisions, ergonomics
from evalkit.datasets import synthetic
from evalkit.layout import to_batch, write_layouts


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def table_by_records(layouts, batch_size: int = 1024):
    """scores.csv's table as it was built before, one record dict per layout (tests compare the
    column-wise table with it)."""
    import pandas as pd

    from evalkit import scoring

    rows = []
    with torch.no_grad():
        for start in range(0, len(layouts), batch_size):
            batch = to_batch(layouts[start : start + batch_size])
            rep = collisions.check(batch)
            for rec, n, m in zip(ergonomics.score(batch).records(), rep.count.tolist(),
                                 rep.min_inside.double().tolist(), strict=True):  # fmt: skip
                rows.append(rec | {"collisions": int(n), "min_inside": m})
    df = pd.DataFrame(rows, columns=list(scoring.COLUMNS))
    for col in scoring.COLUMNS[1:8]:
        df[col] = df[col].astype(float)
    return df


def old_score(path: str, out: str) -> None:
    """`evalkit score FILE --out OUT` as it was: the per-record reader, a dict per layout, pandas' writer."""
    from evalkit import scoring
    from evalkit.io import atomic_write
    from evalkit.layout_bulk import read_layouts_per_record

    layouts = read_layouts_per_record(path)
    df = table_by_records(layouts)
    with atomic_write(out) as fh:
        df.to_csv(fh, index=False, float_format="%.6g", lineterminator="\n")
    gave_up = [bool(lay.meta.get("gave_up", False)) for lay in layouts]
    print(scoring.format_summary(scoring.summary(df, gave_up=gave_up if any(gave_up) else None)))


ROOT = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], root: Path = ROOT) -> float:
    """Seconds one command takes, run with the evalkit of the checkout ``root`` on one thread (as
    the CLI)."""
    path = os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])
    env = os.environ | {"OMP_NUM_THREADS": "1", "PYTHONPATH": path}
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=env, cwd=root)
    return time.perf_counter() - t0


def cli_figure(layouts, repeats: int, against: Path | None = None) -> None:
    """`evalkit score FILE` end to end, new against old (and against another checkout's command
    where given), start-up subtracted; then a stage profile."""
    from evalkit import scoring
    from evalkit.layout_bulk import read_columns

    with tempfile.TemporaryDirectory() as tmp:
        big = write_layouts(Path(tmp) / "rooms.jsonl", layouts)
        tiny = write_layouts(Path(tmp) / "one.jsonl", layouts[:1])
        out = str(Path(tmp) / "scores.csv")
        score = [sys.executable, "-m", "evalkit", "score"]
        commands = {"new": (score, ROOT), "old": ([sys.executable, __file__, "--old-score"], ROOT)}
        if against is not None:
            commands["against"] = (score, against)
        # interleaved; each round times every command on the big file and right after on the tiny
        # one, and the figure is the median over rounds of the difference (a spike in either run of a
        # round moves one difference, not the figure; the best of each file apart would pair a slow
        # tiny run with a fast big one)
        times = {(k, f): [] for k in commands for f in ("big", "tiny")}
        for _ in range(repeats):
            for k, (cmd, root) in commands.items():
                for f, path in (("big", big), ("tiny", tiny)):
                    times[k, f].append(_run([*cmd, str(path), "--out", out], root))
        diff = {k: sorted(b - t for b, t in zip(times[k, "big"], times[k, "tiny"], strict=True)) for k in commands}
        work = {k: statistics.median(diff[k]) for k in commands}
        rate = {k: (len(layouts) - 1) / max(work[k], 1e-9) for k in commands}
        n = len(layouts)
        print(f"\n`evalkit score FILE` on {n} layouts ({big.stat().st_size / 2**20:.1f} MiB), start-up subtracted "
              f"(median of {repeats} rounds of big file - one-layout file):")  # fmt: skip
        labels = {"old": "per-record reader, pandas writer", "against": f"the command of {against}",
                  "new": "this checkout's command"}  # fmt: skip
        for k in commands:
            lo, hi = diff[k][len(diff[k]) // 4], diff[k][(3 * len(diff[k])) // 4]
            print(f"  {labels[k]:<44}{rate[k]:>10,.0f} layouts/s  ({work[k]:.3f} s of work, quartiles "
                  f"{lo:.3f}-{hi:.3f} s; start-up {statistics.median(times[k, 'tiny']):.2f} s)")  # fmt: skip
        print(f"  ratio to the per-record reader: {rate['new'] / rate['old']:.1f}x")
        if against is not None:
            print(f"  ratio to {against}: {rate['new'] / rate['against']:.2f}x")
        verdict = "meets" if rate["new"] >= 20_000 else "MISSES"
        print(f"  target >= 20,000 layouts/s end to end: {verdict} ({rate['new']:,.0f})")

        # where the time of the new path goes, stage by stage in this process (one thread, as the CLI)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        stages = {}
        t0 = time.perf_counter()
        cols = read_columns(big)
        stages["read and validate (bulk)"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        batches = list(cols.take(scoring._by_object_count(cols.object_counts())).batches(1024))
        stages["pad into batches (by object count)"] = time.perf_counter() - t0
        with torch.no_grad():
            t0 = time.perf_counter()
            for b in batches:
                ergonomics.score(b)
            stages["ergonomic loss"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            for b in batches:
                collisions.check(b)
            stages["intersection rule"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        df = scoring.score_columns(cols)
        stages["table (all of the above)"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        scoring.write_scores(df, out)
        stages["write scores.csv"] = time.perf_counter() - t0
        torch.set_num_threads(threads)
        total = sum(v for k, v in stages.items() if not k.startswith("table"))
        print("  where the time goes (one thread, in process):")
        for k, v in stages.items():
            share = "" if k.startswith("table") else f"{v / total:>6.0%}"
            print(f"    {k:<38}{v:>7.3f} s {share}")


def main() -> None:
    if sys.argv[1:2] == ["--old-score"]:  # the command as it was, run as a subprocess by cli_figure
        return old_score(sys.argv[2], sys.argv[4])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=10_000)
    ap.add_argument("--batch-size", type=int, default=2048)
    ap.add_argument("--single", type=int, default=300, help="layouts scored one at a time")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cli-repeats", type=int, default=9, help="rounds of each `evalkit score` command (0: skip)")
    ap.add_argument("--against", type=Path, help="another checkout whose `evalkit score` runs side by side")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    t0 = time.perf_counter()
    layouts = synthetic.generate("bedroom", args.rooms, split="val", seed=0)
    t_gen = time.perf_counter() - t0
    n_obj = sum(len(lay.objects) for lay in layouts) / len(layouts)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"torch {torch.__version__} with {torch.get_num_threads()} threads")
    print(f"data: {len(layouts)} synthetic bedrooms, {n_obj:.1f} objects each on average "
          f"(generated in {t_gen:.2f} s)")

    chunks = [layouts[i : i + args.batch_size] for i in range(0, len(layouts), args.batch_size)]
    batches = [to_batch(c) for c in chunks]

    def batched_scores():
        with torch.no_grad():
            for b in batches:
                ergonomics.score(b)

    def batched_end_to_end():
        with torch.no_grad():
            for c in chunks:
                ergonomics.score(to_batch(c))

    single = layouts[: args.single]

    def one_at_a_time():
        with torch.no_grad():
            for lay in single:
                ergonomics.score(to_batch([lay]))

    def batched_collisions():
        for b in batches:
            collisions.check(b)

    batched_scores()  # warm-up
    # Interleave the measurements round by round and keep each one's best, so that load from other
    # processes on this machine hits both sides alike.
    t_b = t_e = t_c = t_s = float("inf")
    for _ in range(args.repeats):
        t_b = min(t_b, _best(batched_scores, 1))
        t_s = min(t_s, _best(one_at_a_time, 1))
        t_e = min(t_e, _best(batched_end_to_end, 1))
        t_c = min(t_c, _best(batched_collisions, 1))
    rate_b, rate_e = len(layouts) / t_b, len(layouts) / t_e
    rate_s = len(single) / t_s
    print(f"batched (batch {args.batch_size}, tensors ready): {rate_b:,.0f} layouts/s ({t_b:.3f} s)")
    print(f"batched including list-to-tensor conversion:   {rate_e:,.0f} layouts/s ({t_e:.3f} s)")
    print(f"one at a time (same code, {len(single)} layouts):       {rate_s:,.0f} layouts/s ({t_s:.3f} s)")
    print(f"intersection rule, batched:                     {len(layouts) / t_c:,.0f} layouts/s")
    print(f"ratio batched / one at a time: {rate_b / rate_s:.1f}x (end to end {rate_e / rate_s:.1f}x)")
    verdict = "meets" if rate_b >= 10_000 else "MISSES"
    print(f"target >= 10,000 layouts/s batched: {verdict} ({rate_b:,.0f})")
    if args.cli_repeats:
        cli_figure(layouts, args.cli_repeats, args.against)


if __name__ == "__main__":
    main()
