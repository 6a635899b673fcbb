"""``evalkit render``: orbit videos, posters and top-down views of a run's study sets
(``evalkit render RUN``) or of any layouts file (``evalkit render LAYOUTS.jsonl --out DIR``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from evalkit.arguments import count_up_to, positive_int
from evalkit.errors import EvalkitError


def _even_size(text: str) -> int:
    value = positive_int(text)
    if value % 2 or not 16 <= value <= 4096:
        raise argparse.ArgumentTypeError(f"sizes must be even numbers of pixels within 16..4096, got {value}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "render", help="orbit videos, posters and top-down views of layouts (offscreen, CPU or GPU)",
        description="Render a run folder's study sets (every source) into RUN/renders/, or every layout "
        "of a .jsonl file into --out DIR. Options default to the run's [render] section of config.toml; "
        "flags override it. Existing outputs are kept (the command resumes), unless --force.",
    )  # fmt: skip
    p.add_argument("target", type=Path, help="a run folder, or a layouts .jsonl file")
    p.add_argument("--out", type=Path, help="output folder (for a layouts file)")
    p.add_argument("--workers", type=positive_int, default=1, help="local worker processes (default 1)")
    p.add_argument("--scheduler", help="Dask scheduler address (tcp://host:8786) instead of local workers")
    p.add_argument("--frames", type=count_up_to(3600),  # evalkit.render.batch.MAX_FRAMES
                   help="frames per orbit (default 36)")
    p.add_argument("--size", type=_even_size, nargs="+", dest="sizes", metavar="PX",
                   help="square frame sizes; the first is the primary (default 256 512); a size that "
                   "divides a larger one is made from that one's frames, averaged")  # fmt: skip
    p.add_argument("--elevation", type=float, help="camera elevation in degrees (default 45)")
    p.add_argument("--fov", type=float, help="vertical field of view in degrees (default 35)")
    p.add_argument("--fps", type=float, help="video frame rate (default 12)")
    p.add_argument("--formats", help="comma-separated: mp4, gif, webp, glb (default mp4)")
    p.add_argument("--style", choices=("shaded", "semantic"), help="orbit look (default shaded)")
    p.add_argument("--top-style", choices=("shaded", "semantic"), help="top-down look (default shaded)")
    p.add_argument("--top-extent", type=float, help="metres across the top-down view (default: fit the room)")
    p.add_argument("--no-top", action="store_true", help="skip the top-down view")
    p.add_argument("--no-poster", action="store_true", help="skip the poster frames")
    p.add_argument("--no-cutaway", action="store_true", help="keep every wall standing")
    p.add_argument("--future", type=Path, help="3D-FUTURE folder: use its models instead of the procedural kit")
    p.add_argument("--model-info", type=Path, help="3D-FUTURE model_info.json (default: in --future)")
    p.add_argument("--sets", type=int, help="study sets to render (default: [study] sets of the run, 50)")
    p.add_argument("--force", action="store_true", help="render again even where outputs exist")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_render)


def cmd_render(args: argparse.Namespace) -> int:
    from evalkit.executor import executor as executor_for
    from evalkit.io import remove_leftovers
    from evalkit.render import batch
    from evalkit.run import RunFolder

    target: Path = args.target
    if target.is_dir():
        if args.out is not None:
            raise EvalkitError("--out is for a layouts file; a run folder renders into its renders/ folder")
        run = RunFolder(target)
        config = run.config() if run.config_path.exists() else {}
        section = config.get("render", {})
        if not isinstance(section, dict):
            raise EvalkitError(f"{run.config_path}: [render] must be a table")
        options = batch.RenderOptions.from_mapping(section, f"{run.config_path} [render]", base=run.root)
        out_dir = run.renders_dir
    elif target.exists() or target.suffix == ".jsonl":
        if args.out is None:
            raise EvalkitError(f"{target}: a layouts file needs --out DIR")
        options = batch.RenderOptions()
        out_dir = args.out
    else:
        raise EvalkitError(f"{target}: no such run folder or layouts file")
    formats = None
    if args.formats is not None:
        formats = tuple(dict.fromkeys(f.strip() for f in args.formats.split(",") if f.strip()))
    options = options.with_overrides(
        frames=args.frames, sizes=tuple(args.sizes) if args.sizes else None, elevation=args.elevation,
        fov=args.fov, fps=args.fps, formats=formats, style=args.style, top_style=args.top_style,
        top_extent=args.top_extent, top=False if args.no_top else None,
        poster=False if args.no_poster else None, cutaway=False if args.no_cutaway else None,
        future_dir=str(args.future) if args.future else None,
        model_info=str(args.model_info) if args.model_info else None,
    )  # fmt: skip
    if options.future_dir:
        # fail before any worker starts when the folder or its model_info.json is unusable
        from evalkit.render.future import FutureLibrary

        FutureLibrary(options.future_dir, options.model_info, options.cache_dir)
    if target.is_dir():
        if args.sets is not None and args.sets < 0:
            raise EvalkitError(f"--sets must be non-negative, got {args.sets}")
        plan = batch.plan_run(run, sets=args.sets)
    else:
        plan = batch.plan_layouts_file(target, out_dir)
    remove_leftovers(out_dir)  # what a killed render left half-written
    with executor_for(args.workers, args.scheduler) as executor:
        items = batch.items_for(plan, options, force=args.force, workers=executor.workers if not args.scheduler else 1)
        if executor.kind == "inline" and batch.needs_gl(options) and any(batch.pending(item) for item in items):
            _check_gl(options)
        summary = batch.run_items(items, executor, progress=not args.quiet)
    per = sum(summary.per_layout) / len(summary.per_layout) if summary.per_layout else 0.0
    print(f"rendered {summary.rendered} layouts ({summary.files} files, {per:.2f} s each), "
          f"{summary.skipped} already done, into {out_dir} in {summary.seconds:.1f} s")  # fmt: skip
    return 0


def _check_gl(options) -> None:
    """Make the first renderer here, so a missing GL library is one line before any work starts."""
    from evalkit.render.batch import renderer

    renderer(options.sizes[0])
