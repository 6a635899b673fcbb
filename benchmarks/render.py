"""Rendering speed: seconds per 36-frame 256x256 orbit of a ten-object room, from the layout to the
finished MP4 (scene building, floor shadows, camera fit, wall cut-away, drawing, H.264 encoding),
against a bare pyrender loop drawing the same scene along the same camera path through pyrender's
public ``OffscreenRenderer.render``, measured side by side (interleaved) in one run.

    .venv/bin/python benchmarks/render.py [--frames 36] [--size 256] [--repeats 7]

Then the two sizes of the paper's study (``--pair 256 512``, as the pipeline renders them: the
smaller made from the larger's frames) against drawing each size (the way it was before), both
layout -> two MP4s, interleaved.

Targets (2 CPU cores): at most 2 s per orbit; at most 1.3 times the bare loop.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path

from evalkit.layout import FloorPlan, Layout, Object

PI = math.pi


def ten_object_room() -> Layout:
    """A 4 x 4.6 m bedroom: door, window and eight pieces of furniture, a chandelier among them."""
    objs = (
        Object("door", 2.0, -1.4, 0.9, 0.12, PI / 2, h=2.05),
        Object("window", -0.4, 2.3, 1.4, 0.15, PI, h=1.2),
        Object("bed", -0.4, 1.25, 1.6, 2.1, PI, h=0.5),
        Object("side_table", -1.6, 2.02, 0.5, 0.5, PI, h=0.55),
        Object("side_table", 0.8, 2.02, 0.5, 0.5, PI, h=0.55),
        Object("indoor_lamp", 0.8, 2.02, 0.3, 0.3, PI, h=0.45),
        Object("wardrobe_cabinet", -1.0, -1.99, 1.8, 0.6, 0.0, h=2.2),
        Object("desk", 1.65, 0.6, 1.2, 0.6, PI / 2, h=0.75),
        Object("chair", 1.05, 0.6, 0.5, 0.5, -PI / 2, h=0.9),
        Object("chandelier", 0.0, 0.0, 0.6, 0.6, 0.0, h=0.5),
    )
    return Layout("bench/ten-objects", "bedroom", FloorPlan.rectangle(4.0, 4.6), objs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=36)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--no-lit", action="store_true", help="skip the lit-shader reference")
    ap.add_argument("--pair", type=int, nargs=2, default=(256, 512), metavar="PX",
                    help="two sizes rendered together (default 256 512); 0 0 skips that part")
    args = ap.parse_args()

    from evalkit.render import batch, encode, offscreen
    from evalkit.render.scene3d import build_scene

    pyrender = offscreen.gl()
    layout = ten_object_room()
    options = batch.RenderOptions(frames=args.frames, sizes=(args.size,), formats=("mp4",), top=False)
    orbit = options.orbit
    # the renderer the pipeline's worker uses (one per process and size)
    ours = batch.renderer(args.size)
    bare = pyrender.OffscreenRenderer(args.size, args.size)  # untouched: pyrender's public path
    flat = pyrender.RenderFlags.FLAT
    tmp = Path(tempfile.mkdtemp(prefix="evalkit-bench-"))
    video = tmp / "orbit.mp4"

    def cpu() -> float:
        """CPU seconds of this process and its finished children (ffmpeg)."""
        me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime

    def ours_orbit() -> float:
        """The pipeline's own function, as `evalkit render` calls it (the MP4 alone)."""
        t0, c0 = time.perf_counter(), cpu()
        batch.render_layout(layout, tmp / "orbit", options, only={"mp4"})
        c_ours.append(cpu() - c0)
        return time.perf_counter() - t0

    def ours_no_video() -> float:
        t0 = time.perf_counter()
        for _ in ours.orbit(build_scene(layout), orbit):
            pass
        return time.perf_counter() - t0

    def prepared(lit: bool = False):
        """The same pyrender scene our renderer draws, and the orbit's camera path (not timed)."""
        scene = build_scene(layout)
        frames = offscreen.orbit_frames(scene, orbit)
        cam = pyrender.PerspectiveCamera(yfov=math.radians(orbit.fov), znear=0.05, aspectRatio=1.0)
        prep = ours._prepare(scene, "shaded", cam)
        prep.show((False,) * len(scene.walls))  # every wall standing
        if lit:
            prep.scene.ambient_light = [0.3, 0.3, 0.3]
            prep.scene.add(pyrender.DirectionalLight(intensity=3.0), pose=frames[0].pose)
        return prep, frames

    def bare_loop(lit: bool = False) -> float:
        prep, frames = prepared(lit)
        t0, c0 = time.perf_counter(), cpu()
        for f in frames:
            prep.scene.set_pose(prep.camera_node, f.pose)
            bare.render(prep.scene, flags=pyrender.RenderFlags.NONE if lit else flat)
        if not lit:
            c_bare.append(cpu() - c0)
        return time.perf_counter() - t0

    c_ours: list[float] = []
    c_bare: list[float] = []
    ours_orbit(), bare_loop(), ours_no_video()  # warm-up: contexts, shaders, ffmpeg in the page cache
    c_ours.clear(), c_bare.clear()
    load = os.getloadavg()[0]
    t_ours, t_bare, t_draw = [], [], []
    for _ in range(args.repeats):
        t_ours.append(ours_orbit())
        t_bare.append(bare_loop())
        t_draw.append(ours_no_video())
    t_lit = None if args.no_lit else bare_loop(lit=True)

    from OpenGL import GL

    ours._r._platform.make_current()
    gl_name = GL.glGetString(GL.GL_RENDERER).decode()
    ours._r._platform.make_uncurrent()
    frames, size = encode.read_video(video)
    med_ours, med_bare = statistics.median(t_ours), statistics.median(t_bare)
    ratio = med_ours / med_bare
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load average "
          f"{load:.1f} at the start; GL: {gl_name}")  # fmt: skip
    print(f"scene: {layout.id}, {len(layout.objects)} objects; orbit: {args.frames} frames at {args.size}x{args.size}, "
          f"{orbit.elevation:g} deg elevation; MP4 {video.stat().st_size / 1024:.0f} KiB, {len(frames)} frames "
          f"{size[0]}x{size[1]}")  # fmt: skip
    print(f"median of {args.repeats} interleaved runs (min in brackets):")
    print(f"  evalkit, layout -> MP4      {med_ours:6.3f} s per orbit  ({min(t_ours):.3f})")
    print(f"  evalkit, frames only        {statistics.median(t_draw):6.3f} s  ({min(t_draw):.3f})"
          "   [colour-only read-back]")  # fmt: skip
    print(f"  bare pyrender loop          {med_bare:6.3f} s  ({min(t_bare):.3f})"
          f"   [{1000 * med_bare / args.frames:.1f} ms per frame]")  # fmt: skip
    if t_lit is not None:
        print(f"  bare loop, lit shader       {t_lit:6.3f} s   [reference: pyrender's default shader, one light]")
    print(f"ratio evalkit / bare loop: {ratio:.2f} (min-based {min(t_ours) / min(t_bare):.2f}; CPU seconds "
          f"{statistics.median(c_ours):.3f} / {statistics.median(c_bare):.3f} = "
          f"{statistics.median(c_ours) / statistics.median(c_bare):.2f}, ffmpeg included)")  # fmt: skip
    ok_time, ok_ratio = med_ours <= 2.0, ratio <= 1.3
    verdict = {True: "met", False: "MISSED"}
    print(f"targets: <= 2 s per orbit: {verdict[ok_time]}; ratio <= 1.3: {verdict[ok_ratio]}")
    video.unlink()
    if all(args.pair):
        pair(layout, args, tmp)
    tmp.rmdir()


def pair(layout: Layout, args, tmp: Path) -> None:
    """Two sizes from one drawing (the pipeline's way) against drawing each, interleaved."""
    import shutil

    from evalkit.render import batch

    options = batch.RenderOptions(frames=args.frames, sizes=tuple(args.pair), formats=("mp4",), top=False,
                                  poster=False)  # fmt: skip
    derive = batch.drawn_from

    def run(mode: str) -> float:
        batch.drawn_from = derive if mode == "derived" else (lambda sizes: {s: s for s in sizes})
        try:
            t0 = time.perf_counter()
            batch.render_layout(layout, tmp / mode, options)
            return time.perf_counter() - t0
        finally:
            batch.drawn_from = derive
            for p in tmp.glob(f"{mode}*"):
                p.unlink() if p.is_file() else shutil.rmtree(p)

    run("derived"), run("drawn")
    t = {"derived": [], "drawn": []}
    for _ in range(args.repeats):
        for mode in t:
            t[mode].append(run(mode))
    d, e = statistics.median(t["derived"]), statistics.median(t["drawn"])
    print(f"\nsizes {args.pair[0]} and {args.pair[1]}, layout -> two MP4s, median of {args.repeats} interleaved runs:")
    made = batch.drawn_from(args.pair)
    print(f"  smaller made from the larger's frames {d:6.3f} s  ({min(t['derived']):.3f})  [size: drawn at {made}]")
    print(f"  each size drawn                       {e:6.3f} s  ({min(t['drawn']):.3f})")
    print(f"  ratio drawn / made: {e / d:.2f}x")


if __name__ == "__main__":
    main()
