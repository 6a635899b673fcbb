"""``evalkit study ...``: build the HITs, publish and collect them on Mechanical Turk (sandbox by
default), serve them locally, export, simulate and analyse. Heavy imports stay inside the commands
so ``evalkit --help`` stays fast."""

from __future__ import annotations

import argparse
from pathlib import Path

from evalkit.arguments import Parser, fraction, port, positive_int
from evalkit.errors import EvalkitError


def _latent(text: str) -> tuple[str, float]:
    name, sep, value = text.rpartition("=")
    try:
        v = float(value)
    except ValueError:
        v = None
    if not sep or not name or v is None or not -1 <= v <= 1:
        raise argparse.ArgumentTypeError(f"expected METHOD=VALUE with VALUE in [-1, 1], got {text!r}")
    return name, v


def _int_list(text: str) -> list[int]:
    try:
        values = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected whole numbers separated by commas, got {text!r}") from None
    if not values or any(v <= 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive whole numbers, got {text!r}")
    return values


def register(subparsers) -> None:
    st = subparsers.add_parser("study", help="the perceptual realism study (HITs, MTurk, local server, analysis)")
    sub = st.add_subparsers(dest="study_command", required=True, parser_class=Parser)

    b = sub.add_parser("build", help="design, manifest.csv and HIT pages into RUN/study/")
    b.add_argument("run", type=Path)
    b.add_argument("--force", action="store_true", help="rebuild even though HITs are published")
    b.add_argument("--allow-missing-media", action="store_true", help="build before the videos are rendered")
    b.set_defaults(func=cmd_build)

    p = sub.add_parser("publish", help="create the HITs on Mechanical Turk (the sandbox unless --production)")
    p.add_argument("run", type=Path)
    p.add_argument("--production", action="store_true", help="the real marketplace: costs money")
    p.add_argument("--confirm", action="store_true", help="needed with --production, after reading the cost")
    p.add_argument("--max-hits", type=positive_int, help="create at most this many HITs now")
    p.set_defaults(func=cmd_publish)

    c = sub.add_parser("collect", help="fetch submitted assignments into a results CSV")
    c.add_argument("run", type=Path)
    c.add_argument("--production", action="store_true")
    c.add_argument("--out", type=Path, help="default RUN/study/sandbox_results.csv (mturk_results.csv)")
    c.set_defaults(func=cmd_collect)

    s = sub.add_parser("serve", help="the HITs on a local web server for an in-lab study")
    s.add_argument("run", type=Path)
    s.add_argument("--host", default="127.0.0.1", help="127.0.0.1 (default) or 0.0.0.0 for the lab's network")
    s.add_argument("--port", type=port, default=8000)
    s.add_argument("--db", type=Path, help="SQLite file (default RUN/study/local.sqlite)")
    s.add_argument("--max-connections", type=positive_int, default=1000,
                   help="connections served at once; while more are open, requests get 503 (default 1000)")  # fmt: skip
    s.set_defaults(func=cmd_serve)

    e = sub.add_parser("export", help="the local server's answers as a results CSV")
    e.add_argument("run", type=Path)
    e.add_argument("--out", type=Path, required=True)
    e.add_argument("--db", type=Path)
    e.set_defaults(func=cmd_export)

    m = sub.add_parser("simulate", help="simulated workers answer the built HITs (labelled simulated)")
    m.add_argument("run", type=Path)
    m.add_argument("--out", type=Path, help="default RUN/study/simulated_results.csv")
    m.add_argument("--latent", type=_latent, action="append", default=[], metavar="METHOD=VALUE",
                   help="latent realism of a method in [-1, 1] (repeat per method)")  # fmt: skip
    m.add_argument("--noise", type=float, default=0.15, help="answer noise per showing, score units")
    m.add_argument("--careless", type=fraction, default=0.10, help="share of careless workers")
    m.add_argument("--fast", type=fraction, default=0.10, help="share of fast clickers")
    m.add_argument("--workers", type=positive_int, help="workers per HIT (default: the design's)")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--power", type=_int_list, metavar="W1,W2,...",
                   help="power analysis instead: CI widths for these numbers of workers per pair")  # fmt: skip
    m.add_argument("--runs", type=positive_int, default=20, help="simulated studies per number of workers")
    m.set_defaults(func=cmd_simulate)

    a = sub.add_parser("analyze", help="filters, realism per method with CIs, tests, agreement")
    a.add_argument("--manifest", type=Path, required=True)
    a.add_argument("--results", type=Path, nargs="+", required=True, help="batch CSVs and/or collect's .jsonl")
    a.add_argument("--out", type=Path, required=True)
    a.add_argument("--bootstrap", type=positive_int, help="replicates (default from design.json, 2000)")
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--skip-malformed", action="store_true", help="skip unreadable rows (listed) instead of failing")
    a.set_defaults(func=cmd_analyze)


def _run(path: Path):
    from evalkit.run import RunFolder

    if not path.is_dir():
        raise EvalkitError(f"{path}: no such run folder")
    return RunFolder(path)


def _cfg(run):
    from study.config import load_study_config

    return load_study_config(run.config_path)


def cmd_build(args: argparse.Namespace) -> int:
    from study.build import build_study

    run = _run(args.run)
    s = build_study(run, _cfg(run), force=args.force, allow_missing_media=args.allow_missing_media)
    print(f"{s['hits']} HITs, {s['pairs']} pairs of {len(s['methods'])} methods x {len(s['sets'])} sets, "
          f"{s['comparisons']} comparisons, {s['assignments']} assignments; wrote {run.study_dir}")  # fmt: skip
    if s["missing_media"]:
        print(f"warning: {s['missing_media']} videos are not rendered yet")
    if not s["pages"]["batch"]:
        print("no MTurk pages: set [study] media_base_url (where renders/ is hosted) to write them")
    return 0


def cmd_publish(args: argparse.Namespace) -> int:
    from study.mturk import make_client, publish

    run = _run(args.run)
    publish(run, _cfg(run), make_client(args.production), production=args.production, confirm=args.confirm,
            max_hits=args.max_hits)  # fmt: skip
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from study.mturk import collect, make_client

    run = _run(args.run)
    collect(run, _cfg(run), make_client(args.production), production=args.production, out=args.out)
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from study.server import StudyServer

    run = _run(args.run)
    server = StudyServer(run, _cfg(run), host=args.host, port=args.port, db=args.db,
                         max_connections=args.max_connections)  # fmt: skip
    print(f"study server on {server.url}/ (answers in {server.db.path}); Ctrl-C stops it")
    server.serve_forever()
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from study.server import export

    run = _run(args.run)
    n = export(run, _cfg(run), args.out, db=args.db)
    print(f"wrote {n} assignments to {args.out}")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from study.build import load_design_json, manifest_path
    from study.design import read_manifest
    from study.simulate import Spec, default_latent, power, simulate, write_simulation

    run = _run(args.run)
    cfg = _cfg(run)
    manifest = read_manifest(manifest_path(run))
    design = load_design_json(run.study_dir / "design.json")
    methods = list(dict.fromkeys(c.method for c in manifest if not c.sentinel))
    latent = default_latent(methods) | dict(args.latent)
    unknown = sorted(set(latent) - set(methods))
    if unknown:
        raise EvalkitError(f"--latent: {', '.join(unknown)} not in the study (methods: {', '.join(methods)})")
    spec = Spec(latent=latent, noise=args.noise, careless=args.careless, fast=args.fast,
                workers_per_hit=args.workers or design["parameters"]["workers"], seed=args.seed)  # fmt: skip
    if args.power:
        table = power(manifest, spec, args.power, args.runs, settings=cfg.analysis_settings())
        out = args.out or run.study_dir / "simulated_power.csv"
        from evalkit.io import atomic_write

        with atomic_write(out) as fh:
            table.to_csv(fh, index=False, float_format="%.4g", lineterminator="\n")
        print("SIMULATED power analysis (not real data)")
        print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
        print(f"wrote {out}")
        return 0
    try:
        sim = simulate(manifest, spec, title=cfg.title, reward=cfg.reward)
    except ValueError as exc:
        raise EvalkitError(f"simulate: {exc}") from None
    out = args.out or run.study_dir / "simulated_results.csv"
    csv_path, truth = write_simulation(sim, out)
    kinds = list(sim.truth["workers"].values())
    print(f"SIMULATED: {len(sim.rows)} assignments by {len(kinds)} simulated workers "
          f"({kinds.count('careless')} careless, {kinds.count('fast')} fast); "
          f"wrote {csv_path} and {truth}")  # fmt: skip
    return 0


def _relative(path: Path, start: Path) -> str:
    import os

    try:
        return Path(os.path.relpath(Path(path).resolve(), Path(start).resolve())).as_posix()
    except ValueError:  # another drive
        return str(path)


def cmd_analyze(args: argparse.Namespace) -> int:
    from study.analysis import Settings, analyze, write_analysis
    from study.build import load_design_json
    from study.design import file_hash, read_manifest
    from study.results import read_results

    manifest = read_manifest(args.manifest)
    design_path = args.manifest.parent / "design.json"
    params = load_design_json(design_path)["parameters"] if design_path.exists() else {}
    settings = Settings.from_dict(params, bootstrap=args.bootstrap, seed=args.seed)
    results = read_results(args.results, skip_malformed=args.skip_malformed)
    a = analyze(manifest, results, settings, skip_malformed=args.skip_malformed)
    # paths as seen from the output folder: a run moved or rebuilt elsewhere writes the same summary
    inputs = {"manifest": _relative(args.manifest, args.out), "manifest_sha256": file_hash(args.manifest),
              "results": [_relative(p, args.out) for p in args.results], "settings": settings.__dict__}  # fmt: skip
    write_analysis(a, args.out, inputs)
    if a.notes["data"] == "simulated":
        print("SIMULATED DATA: these numbers come from simulated workers, not people")
    for line in a.notes["skipped"]:
        print(f"skipped: {line}")
    print(a.funnel.to_string(index=False))
    print(a.realism.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"agreement (Krippendorff's alpha, interval) kept workers: {a.agreement['kept']['alpha_interval']:.3f}, "
          f"all workers: {a.agreement['all']['alpha_interval']:.3f}")  # fmt: skip
    print(f"wrote {args.out}")
    return 0
