"""``evalkit render``: a layouts file into a folder, a run folder's study sets into renders/, resuming,
options from config.toml and flags, one-line errors."""

from __future__ import annotations

import csv
import os

import numpy as np
import pytest
from conftest import room
from render_helpers import PI, spread_room

from evalkit.cli import main
from evalkit.layout import Layout, Object, write_layouts
from evalkit.render import encode
from evalkit.run import RunFolder, choose_study_sets, layout_id, safe_name

FAST = ["--size", "64", "--frames", "4"]


def _two(tmp_path):
    a = spread_room()
    b = room(Object("sofa", 0, -2.4, 2.0, 0.9, 0.0), Object("door", 3, 0, 0.9, 0.1, PI / 2), id="living/1")
    return write_layouts(tmp_path / "in.jsonl", [a, b])


def test_layouts_file_renders_every_output(tmp_path, capsys):
    src = _two(tmp_path)
    out = tmp_path / "out"
    assert main(["render", str(src), "--out", str(out), *FAST, "--formats", "mp4,gif,webp,glb", "--quiet"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(f"{stem}{ext}" for stem in ("spread", "living__1")
                           for ext in (".mp4", ".gif", ".webp", ".glb", ".png", "_top.png"))  # fmt: skip
    frames, size = encode.read_video(out / "spread.mp4")
    assert len(frames) == 4 and size == (64, 64)
    from PIL import Image

    poster = np.asarray(Image.open(out / "spread.png"))
    assert poster.shape == (64, 64, 3) and np.abs(poster.astype(int) - frames[0].astype(int)).mean() < 8
    assert len(encode.read_video(out / "living__1.gif")[0]) == 4
    assert "rendered 2 layouts" in capsys.readouterr().out


def test_a_second_run_resumes(tmp_path, capsys):
    src = _two(tmp_path)
    out = tmp_path / "out"
    assert main(["render", str(src), "--out", str(out), *FAST, "--quiet"]) == 0
    capsys.readouterr()
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert main(["render", str(src), "--out", str(out), *FAST, "--quiet"]) == 0
    assert "rendered 0 layouts" in capsys.readouterr().out
    # a killed run leaves at most a hidden temporary file and a missing output: only that is redone
    (out / "spread_top.png").unlink()
    (out / ".spread.mp4.x1y2.tmp.mp4").write_bytes(b"half")
    assert main(["render", str(src), "--out", str(out), *FAST, "--quiet"]) == 0
    assert "rendered 1 layouts (1 files" in capsys.readouterr().out
    after = {p.name: p.stat().st_mtime_ns for p in out.iterdir() if not p.name.startswith(".")}
    assert set(after) == set(before)
    assert all(after[n] == before[n] for n in before if n != "spread_top.png")
    # --force renders everything again
    assert main(["render", str(src), "--out", str(out), *FAST, "--quiet", "--force", "--no-top"]) == 0
    assert "rendered 2 layouts (4 files" in capsys.readouterr().out


def _run_folder(tmp_path) -> RunFolder:
    run = RunFolder(tmp_path / "run")
    run.root.mkdir()
    run.config_path.write_text('[study]\nsets = 2\nseed = 3\n\n[render]\nframes = 3\nsizes = [64, 96]\n'
                               'formats = ["mp4"]\nelevation = 50\n')  # fmt: skip
    rows = []
    fps = ["bedroom-0001", "bedroom-0002"]
    for fp in fps:
        for source in ("ground-truth", "method-a"):
            lays = []
            for var in range(2):
                x = -1.0 + var
                lays.append(Layout(layout_id(fp, source, var), "bedroom", room().floor_plan,
                                   (Object("bed", x, 0, 1.6, 2.0, 0.0), Object("door", 3, 1, 0.9, 0.1, PI / 2)),
                                   {"source": source, "floor_plan_id": fp, "variation": var}))  # fmt: skip
            write_layouts(run.layouts_path(source, fp), lays)
        for var in range(2):
            kept = 0 if (fp, var) == ("bedroom-0002", 1) else 1
            rows.append({"set_id": f"{fp}/{var:02d}", "floor_plan_id": fp, "variation": var, "kept": kept,
                         "reason": "", "source": "", "pair": ""})  # fmt: skip
    with open(run.sets_csv, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return run


def test_run_folder_renders_the_study_sets_of_every_source(tmp_path, capsys):
    run = _run_folder(tmp_path)
    assert main(["render", str(run.root), "--quiet"]) == 0
    kept = ["bedroom-0001/00", "bedroom-0001/01", "bedroom-0002/00"]
    chosen = choose_study_sets(kept, 2, 3)
    expected = set()
    for sid in chosen:
        fp, var = sid.split("/")
        for source in ("ground-truth", "method-a"):
            stem = run.render_stem(source, layout_id(fp, source, int(var)))
            for tail in (".mp4", ".png", "_96.mp4", "_96.png", "_top.png"):
                expected.add(os.path.relpath(f"{stem}{tail}", run.root))
    got = {os.path.relpath(p, run.root) for p in run.renders_dir.rglob("*") if p.is_file()}
    assert got == expected
    fp, var = chosen[0].split("/")
    stem = run.render_stem("method-a", layout_id(fp, "method-a", int(var)))
    frames, size = encode.read_video(f"{stem}_96.mp4")
    assert len(frames) == 3 and size == (96, 96)  # [render] frames and sizes
    assert "rendered 4 layouts" in capsys.readouterr().out
    # flags override the config; outputs that exist are kept
    assert main(["render", str(run.root), "--quiet", "--size", "64", "--formats", "gif"]) == 0
    assert len(list(run.renders_dir.rglob("*.gif"))) == 4


def test_run_folder_errors_are_one_line(tmp_path, capsys):
    run = _run_folder(tmp_path)
    text = run.config_path.read_text()
    run.config_path.write_text(text + "colour = 'red'\n")
    assert main(["render", str(run.root)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "config.toml [render]: colour: unknown key 'colour'" in err
    run.config_path.write_text(text.replace("frames = 3", "frames = 'many'"))
    assert main(["render", str(run.root)]) == 2
    assert "frames: must be a whole number" in capsys.readouterr().err
    run.config_path.write_text(text)
    os.unlink(run.layouts_path("method-a", "bedroom-0001"))
    assert main(["render", str(run.root), "--sets", "3"]) == 2
    err = capsys.readouterr().err
    assert "method-a/bedroom-0001.jsonl: missing" in err and len(err.strip().splitlines()) == 1
    with open(run.sets_csv, "a") as fh:
        fh.write("x/00,x,zero,1,,,\n")
    assert main(["render", str(run.root)]) == 2
    assert "sets.csv:6: variation: must be a whole number" in capsys.readouterr().err
    assert not run.renders_dir.exists()


def test_usage_errors(tmp_path, capsys):
    src = _two(tmp_path)
    assert main(["render", str(src)]) == 2
    assert "needs --out" in capsys.readouterr().err
    assert main(["render", str(tmp_path / "nope.jsonl"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["render", str(src), "--out", str(tmp_path / "o"), "--size", "63"])
    assert exc.value.code == 2
    assert main(["render", str(src), "--out", str(tmp_path / "o"), "--formats", "avi"]) == 2
    assert "unknown format 'avi'" in capsys.readouterr().err
    assert main(["render", str(src), "--out", str(tmp_path / "o"), "--future", str(tmp_path / "none")]) == 2
    assert "no such 3D-FUTURE folder" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_parallel_workers(tmp_path, capsys):
    src = _two(tmp_path)
    out = tmp_path / "out"
    assert main(["render", str(src), "--out", str(out), *FAST, "--workers", "2", "--quiet"]) == 0
    assert len(list(out.glob("*.mp4"))) == 2 and len(list(out.glob("*_top.png"))) == 2
    assert "rendered 2 layouts" in capsys.readouterr().out


@pytest.mark.slow
def test_default_orbit_36_frames_at_256_and_512(tmp_path):
    src = write_layouts(tmp_path / "one.jsonl", [spread_room()])
    out = tmp_path / "out"
    assert main(["render", str(src), "--out", str(out), "--quiet"]) == 0
    name = safe_name("spread")
    for tail, size in (("", 256), ("_512", 512)):
        frames, got = encode.read_video(out / f"{name}{tail}.mp4")
        assert len(frames) == 36 and got == (size, size)
        diffs = [np.abs(a.astype(int) - b.astype(int)).mean() for a, b in zip(frames, frames[1:], strict=False)]
        assert min(diffs) > 1
    from PIL import Image

    assert Image.open(out / f"{name}_top.png").size == (256, 256)


@pytest.mark.slow
def test_dask_scheduler(tmp_path, capsys):
    """The same items on a Dask cluster: a local one here, in this process (the --workers test covers
    pickling the work to other processes) with two worker threads, so each thread must get its own
    renderer (a GL context stays current in the thread that made it)."""
    distributed = pytest.importorskip("distributed")
    src = _two(tmp_path)
    out = tmp_path / "out"
    import logging

    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None,
                                  worker_dashboard_address=None, silence_logs=logging.CRITICAL) as cluster:  # fmt: skip
        assert main(["render", str(src), "--out", str(out), *FAST, "--scheduler", cluster.scheduler_address,
                     "--quiet"]) == 0  # fmt: skip
    assert len(list(out.glob("*.mp4"))) == 2 and len(list(out.glob("*_top.png"))) == 2
    assert "rendered 2 layouts" in capsys.readouterr().out


def test_glb_export_alone_needs_no_gl(tmp_path, capsys):
    """`--formats glb --no-top --no-poster` writes the 3D scenes without making a GL context (so it
    works on a machine without EGL: the variable below would break any EGL start-up)."""
    import subprocess
    import sys

    src = _two(tmp_path)
    env = {**os.environ, "__EGL_VENDOR_LIBRARY_FILENAMES": str(tmp_path / "none.json")}
    cmd = [sys.executable, "-m", "evalkit", "render", str(src), "--out", str(tmp_path / "g"), "--formats", "glb",
           "--no-top", "--no-poster", "--quiet"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert sorted(p.name for p in (tmp_path / "g").iterdir()) == ["living__1.glb", "spread.glb"]
