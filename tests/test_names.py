"""Names never escape their folder; two ids never share a file; a rerun removes its leftovers; every
declared config section is checked before any stage; large floor plans are checked vectorised."""

from __future__ import annotations

import json
import os
import random

import pytest

from evalkit import layout as layout_mod
from evalkit.cli import main
from evalkit.config import Key, Section, check_section, register_section, sections
from evalkit.errors import EvalkitError
from evalkit.io import is_leftover, remove_leftovers, temp_beside
from evalkit.run import RunFolder, safe_name, within

BAD_NAMES = ["..", ".", "a/b", "a/../.."]
DATA = "[data]\nrooms = 2\ntrain_rooms = 3\n[generate]\nvariations = 1\n"


def snapshot(root):
    return sorted((str(p.relative_to(root)), p.stat().st_mtime_ns) for p in root.rglob("*"))


@pytest.mark.parametrize("name", BAD_NAMES)
@pytest.mark.parametrize("what", ["run", "source"])
def test_bad_run_and_source_names_are_refused_and_nothing_is_written_or_deleted(tmp_path, capsys, monkeypatch,
                                                                                name, what):
    work = tmp_path / "work" / "deep"  # the current directory; its parents hold the user's files
    work.mkdir(parents=True)
    (tmp_path / "keep.txt").write_text("mine")
    (work / "keep.txt").write_text("mine too")
    monkeypatch.chdir(work)
    head = f'[run]\nname = {json.dumps(name)}\n' if what == "run" else ""
    source = json.dumps(name) if what == "source" else "r"
    src = f'[sources.{source}]\nsampler = "random"\n'
    cfg = work / "c.toml"
    cfg.write_text(head + DATA + src)
    before = snapshot(tmp_path)
    for command in (["generate", str(cfg)], ["pipeline", str(cfg)]):
        assert main(command) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"{what} name {name!r}: use a letter or digit first" in err[0]
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("name", [*BAD_NAMES, "m<img src=x>", "-rf", ""])
def test_every_path_from_a_name_is_checked_in_one_helper(tmp_path, name):
    run = RunFolder(tmp_path / "run")
    for build in (lambda: run.source_dir(name), lambda: run.layouts_path(name, "fp"),
                  lambda: run.render_stem(name, "fp/x/00"), lambda: within(tmp_path, name)):
        with pytest.raises(EvalkitError, match="use a letter or digit first"):
            build()
    # ids are made safe, never refused: their file names follow the same rule and stay inside
    assert run.layouts_path("ok", name).parent == run.layouts_dir / "ok"
    assert safe_name(name)[0].isalnum() and "/" not in safe_name(name)


def test_a_symbolic_link_out_of_the_folder_is_refused(tmp_path):
    (tmp_path / "run" / "layouts").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    os.symlink(tmp_path / "elsewhere", tmp_path / "run" / "layouts" / "src")
    with pytest.raises(EvalkitError, match="lies outside"):
        RunFolder(tmp_path / "run").source_dir("src")


def test_two_floor_plan_ids_with_one_file_name_are_refused_naming_both(tmp_path, capsys):
    from evalkit.datasets import synthetic
    from evalkit.layout import write_layouts

    lays = synthetic.generate("bedroom", 2, split="val", seed=0)
    lays = [lay.with_objects(lay.objects, id=i, meta={}) for lay, i in zip(lays, ["room 1", "room_1"], strict=True)]
    write_layouts(tmp_path / "d.jsonl", lays)
    cfg = tmp_path / "c.toml"
    cfg.write_text('[data]\nkind = "jsonl"\npath = "d.jsonl"\n[generate]\nvariations = 1\n'
                   '[sources.r]\nsampler = "ground-truth"\n')
    assert main(["generate", str(cfg), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'room 1' and 'room_1' give the same file name 'room_1'" in err[0]
    assert not (tmp_path / "run").exists()


def test_a_rerun_removes_the_temporary_files_a_killed_run_left(tmp_path):
    from evalkit import stages

    cfg = tmp_path / "c.toml"
    cfg.write_text(DATA + '[sources.r]\nsampler = "random"\n')
    run = stages.generate(cfg, folder=tmp_path / "run", progress=False)
    files = sorted(run.layouts_dir.rglob("*.jsonl"))
    left = [temp_beside(files[0]), temp_beside(run.manifest_path), temp_beside(run.sets_csv)]
    other = run.layouts_dir / "r" / ".notes.tmp"  # not a name evalkit makes: kept
    other.write_text("x")
    assert all(is_leftover(p) for p in left) and not is_leftover(other)
    stages.generate(cfg, folder=tmp_path / "run", progress=False)
    assert not left[0].exists() and not left[1].exists() and left[2].exists()  # sets.csv is filter's
    stages.filter_sets(run.root, progress=False)
    assert not left[2].exists() and other.exists()
    assert remove_leftovers(tmp_path / "missing") == 0


def test_a_section_declared_by_another_package_is_checked_with_the_rest():
    register_section("example_metrics", {"samples": Key(int, 10, minimum=1, maximum=1000)})
    try:
        assert "example_metrics" in sections()
        sec = Section("c.toml", "[example_metrics]\nsampels = 5\n", "example_metrics", {"sampels": 5})
        with pytest.raises(EvalkitError, match=r"c.toml:2: example_metrics.sampels: unknown key 'sampels' "
                                               r"\(did you mean 'samples'\?\)"):
            check_section(sec)
        ok = Section("c.toml", "", "example_metrics", {"samples": 5})
        assert check_section(ok) == {"samples": 5}
    finally:
        sections().pop("example_metrics")


def test_threshold_and_port_on_the_command_line(tmp_path, capsys):
    run = str(tmp_path)
    for argv in (["filter", run, "--threshold", "nan"], ["filter", run, "--threshold", "0"],
                 ["study", "serve", run, "--port", "0"], ["study", "serve", run, "--port", "70000"]):
        with pytest.raises(SystemExit) as info:
            main(argv)
        assert info.value.code == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_the_vectorised_floor_plan_check_agrees_with_the_loop():
    rng = random.Random(0)
    for _ in range(400):
        n = rng.randint(4, 14)
        v = [(rng.randint(-3, 3) * 0.5, rng.randint(-3, 3) * 0.5) for _ in range(n)]
        loop = layout_mod._self_intersection(v)
        assert layout_mod._self_intersection_vectorised(v) == loop
    import math

    n = layout_mod.MAX_VERTICES
    circle = [(10 * math.cos(2 * math.pi * k / n), 10 * math.sin(2 * math.pi * k / n)) for k in range(n)]
    assert layout_mod._self_intersection(circle) is None
    bowtie = circle[: n // 2] + [(0.0, 20.0)] + circle[n // 2 :] + [(0.0, -20.0)]
    assert layout_mod._self_intersection(bowtie) is not None
