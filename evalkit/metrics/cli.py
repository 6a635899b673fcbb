"""``evalkit metrics RUN``: the command line of :mod:`evalkit.metrics.stage`. Only argparse here, so
that every ``evalkit`` command starts without the metrics' imports (pandas, scipy, matplotlib)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from evalkit.errors import EvalkitError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("metrics", help="FID, KID, SCA, category KL and plausibility per source",
                       description="The field's standard metrics for every source of a run folder, with "
                       "intervals: writes RUN/metrics.csv and RUN/metrics/. Options come from the run's "
                       "[metrics] config section.")  # fmt: skip
    p.add_argument("run", type=Path, nargs="?", help="the run folder (runs/<name>)")
    p.add_argument("--list", action="store_true", help="list the known metrics (built-in and installed) and exit")
    p.add_argument("--inception", type=Path, help="the TorchScript Inception network (default: evalkit[metrics]'s)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_metrics)


def _cmd_metrics(args: argparse.Namespace) -> int:
    if args.list:
        from evalkit.metrics import base

        defaults = set(base.defaults())
        for name in base.names():
            try:
                cls = base.resolve(name)
            except EvalkitError as exc:
                print(f"{name:<20} cannot be loaded: {exc}")
                continue
            better = f"best at {cls.target:g}" if cls.better == "target" and cls.target is not None else \
                f"{cls.better} is better"  # fmt: skip
            print(f"{name:<20} {cls.label} ({better}{'' if name in defaults else '; on request'})")
        return 0
    if args.run is None:
        raise EvalkitError("evalkit metrics: name a run folder (or --list)")
    if not args.run.is_dir():
        raise EvalkitError(f"{args.run}: no such run folder")
    if args.inception is not None and not args.inception.is_file():
        raise EvalkitError(f"--inception {args.inception}: no such file")
    from evalkit.metrics.stage import metrics_run

    metrics_run(args.run, inception=args.inception, progress=not args.quiet)
    sys.stdout.flush()
    return 0
