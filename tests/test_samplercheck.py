"""``evalkit sampler check`` and the README's "Add your generator": the example, taken from the
README itself, keeps the contract, packages with its entry point and runs through a pipeline to a
labelled report; broken samplers are named rule by rule; every built-in sampler keeps the contract."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pandas as pd
import pytest

from evalkit import samplercheck, samplers
from evalkit.cli import main
from evalkit.layout import read_layouts

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = Path(__file__).parent / "fixtures"


def readme_files() -> dict[str, str]:
    """The files of the README's "Add your generator" section: each code block that starts with
    ``# <file name>``, by that name."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("\n## Add your generator\n", 1)[1].split("\n## ", 1)[0]
    files = {}
    for body in re.findall(r"^```\w+\n(.*?)^```", section, re.S | re.M):
        first = body.splitlines()[0]
        if re.fullmatch(r"# [\w.-]+\.\w+", first):
            files[first[2:]] = body
    return files


@pytest.fixture
def user_folder(tmp_path, monkeypatch):
    """A new user's folder holding the README's files, as the current folder."""
    files = readme_files()
    assert set(files) == {"mygen.py", "mygen.toml", "pyproject.toml"}
    for name, body in files.items():
        (tmp_path / name).write_text(body)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", list(sys.path))  # the check may add the folder; undo it after
    yield tmp_path
    sys.modules.pop("mygen", None)


def _lines(capsys) -> list[str]:
    return capsys.readouterr().out.strip().splitlines()


def test_readme_example_keeps_the_contract(user_folder, capsys):
    assert main(["sampler", "check", "mygen:MyGenerator", "--option", "bed_width=1.8"]) == 0
    out = _lines(capsys)
    assert [ln.split()[1] for ln in out if ln.startswith("ok ")] == list(samplercheck.RULES)
    assert not [ln for ln in out if ln.startswith("FAIL")]
    assert re.search(r"speed: [\d.]+ layouts per second \(12 layouts", "\n".join(out))
    assert out[-1] == "mygen:MyGenerator: the sampler keeps the contract"


def test_the_evalkit_script_finds_a_class_in_the_current_folder(user_folder):
    # the `evalkit` console script, unlike `python -m evalkit`, has no current folder on its path
    code = ("import os, sys; sys.path[:] = [p for p in sys.path if p not in ('', os.getcwd())]; "
            "from evalkit.cli import main; sys.exit(main(['sampler', 'check', 'mygen:MyGenerator', '--n', '1']))")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", code], cwd=user_folder, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.strip().splitlines()[-1] == "mygen:MyGenerator: the sampler keeps the contract"


def test_readme_package_finds_the_example_by_its_entry_point_name(user_folder, capsys, monkeypatch):
    pytest.importorskip("setuptools")
    project = tomllib.loads((user_folder / "pyproject.toml").read_text())
    assert project["project"]["entry-points"][samplers.ENTRY_POINT_GROUP] == {"mygen": "mygen:MyGenerator"}
    # build the README's package as pip would, and put the unpacked wheel (module and its
    # entry points) on the path instead of installing it into the shared environment
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(user_folder / "dist"), str(user_folder)], capture_output=True, text=True)
    assert built.returncode == 0, built.stderr
    [wheel] = (user_folder / "dist").glob("mygen-0.1.0-*.whl")
    site = user_folder / "site"
    zipfile.ZipFile(wheel).extractall(site)
    (user_folder / "mygen.py").unlink()  # from here on only the package provides it
    monkeypatch.syspath_prepend(str(site))
    assert "mygen" in samplers.names()
    assert main(["sampler", "check", "mygen", "--option", "bed_width=1.8", "--n", "2"]) == 0
    assert _lines(capsys)[-1] == "mygen: the sampler keeps the contract"


def _labelled_everywhere(run: Path, sources: set[str], methods: list[str]) -> None:
    """Every table of the run and its report names each row's source, and only these sources."""
    scores = pd.read_csv(run / "scores.csv", dtype=str, keep_default_na=False)
    assert set(scores["source"]) == sources and (scores["floor_plan_id"] != "").all()
    for src in sources:
        for path in (run / "layouts" / src).glob("*.jsonl"):
            for v, lay in enumerate(read_layouts(path)):
                assert (lay.meta["source"], lay.meta["variation"], lay.id) == (src, v, f"{path.stem}/{src}/{v:02d}")
    tables = run / "report" / "tables"
    for name in ("ergo_study_sets", "ergo_all_layouts", "activities_by_source", "geometry_by_source", "category_stats",
                 "metrics_by_source"):
        t = pd.read_csv(tables / f"{name}.csv", dtype=str, keep_default_na=False)
        assert sorted(t["source"]) == sorted(sources), name
    realism = pd.read_csv(tables / "realism.csv", dtype=str, keep_default_na=False)
    assert list(realism["method"]) == methods
    head = json.loads((run / "report" / "headline.json").read_text())
    for key in ("mean_ergo_study_sets", "mean_ergo_all_complete_layouts", "with_intersection", "category_kl"):
        assert set(head[key]) == sources, key
    assert set(head["realism"]) == set(methods)
    page = (run / "report" / "index.html").read_text()
    assert all(f"mean ergo, study sets: {s}" in page for s in sources)


@pytest.mark.slow
def test_readme_example_runs_through_a_pipeline_to_a_labelled_report(user_folder, capsys):
    assert main(["pipeline", "mygen.toml", "--out", str(user_folder / "run")]) == 0
    assert "report:" in capsys.readouterr().out
    _labelled_everywhere(user_folder / "run", {"ground-truth", "mygen"}, ["mygen"])
    lay = read_layouts(user_folder / "run" / "layouts" / "mygen" / "bedroom-val-0000.jsonl")[1]
    assert lay.meta == {"source": "mygen", "floor_plan_id": "bedroom-val-0000", "variation": 1, "seed": 0}


@pytest.mark.slow
def test_a_sampler_that_leaves_meta_empty_gets_a_complete_labelled_report(tmp_path, monkeypatch):
    # "None" is a name pandas would read as a missing value: the report must keep it as the name
    monkeypatch.syspath_prepend(str(FIXTURES))
    cfg = tmp_path / "bare.toml"
    cfg.write_text('[data]\nrooms = 3\ntrain_rooms = 10\n[generate]\nvariations = 2\n'
                   '[sources.None]\nsampler = "contract_samplers:Plain"\n'
                   '[study]\nmethods = ["None"]\nsets = 3\n[pipeline]\nrender = false\n')  # fmt: skip
    assert main(["pipeline", str(cfg), "--out", str(tmp_path / "run")]) == 0
    _labelled_everywhere(tmp_path / "run", {"ground-truth", "None"}, ["None"])


@pytest.mark.parametrize(
    "cls,broken",
    [
        ("Nondeterministic", {"deterministic", "batch"}),  # alone it differs from the batch as well
        ("BatchDependent", {"batch"}),
        ("MovesWindow", {"fixed"}),
        ("ReturnsNaN", {"finite"}),
    ],
)
def test_broken_samplers_are_named_rule_by_rule(cls, broken, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(FIXTURES))
    assert main(["sampler", "check", f"contract_samplers:{cls}"]) == 1
    out = _lines(capsys)
    fails = [ln for ln in out if ln.startswith("FAIL")]
    assert {ln.split()[1] for ln in fails} == broken
    assert out[-1] == f"contract_samplers:{cls}: {len(broken)} rules broken: " + ", ".join(
        r for r in samplercheck.RULES if r in broken)
    text = "\n".join(fails)
    if cls == "ReturnsNaN":
        assert "objects[" in text and ".d is nan, not a finite number (12 of 12 layouts)" in text
    if cls == "MovesWindow":
        assert "the condition's window at (" in text and "changed or missing" in text
    if cls == "BatchDependent":
        assert "floor plan 'check-l-shape-1' variation 0: alone, not in the batch, it gave other layouts" in text
    if cls == "Nondeterministic":
        assert "the same seed gave other layouts (objects[" in text


def test_other_broken_rules_and_an_unbuildable_sampler(monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(FIXTURES))
    rooms = samplercheck.check_rooms()
    conds = [lay.condition() for lay in rooms]
    from contract_samplers import Plain

    def broken(**kw):
        return set(samplercheck.run_check(Plain(**kw), conds, 2, 0).broken)

    assert broken() == set()
    assert broken(room_type="livingroom") == {"room_type"}
    assert broken(category="sofa_bed") == {"categories"}
    assert broken(same_id=True) == {"ids"}
    assert broken(meta={"when": object()}) == {"meta"}

    class Short(Plain):
        def sample(self, conditions, n, *, seed):
            return [lays[:-1] for lays in super().sample(conditions, n, seed=seed)]

    class Raises(Plain):
        def sample(self, conditions, n, *, seed):
            raise ValueError("no model loaded")

    assert set(samplercheck.run_check(Short(), conds, 2, 0).broken) == {"count"}
    [fail] = samplercheck.run_check(Raises(), conds, 2, 0).findings
    assert fail.rule == "runs" and not fail.ok and "sample() raised ValueError: no model loaded (at " in fail.text
    assert main(["sampler", "check", "contract_samplers:Nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot be loaded" in err[0]
    assert main(["sampler", "check", "random", "--option", "depth=3"]) == 2
    assert "--option: sampler 'random' takes no options" in capsys.readouterr().err


def test_check_rooms_are_rectangular_and_l_shaped_and_one_is_far_from_the_origin():
    rooms = samplercheck.check_rooms()
    assert [lay.floor_plan.is_rectangle for lay in rooms] == [True, False, False]
    assert all(any(o.category == "window" for o in lay.objects) and lay.furniture for lay in rooms)
    xmin, ymin, _, _ = rooms[-1].floor_plan.bounds
    assert xmin > 1 and ymin > 0
    assert samplercheck.parse_option("x=1.5") == ("x", 1.5)
    assert samplercheck.parse_option("checkpoint=demo-full") == ("checkpoint", "demo-full")
    assert samplercheck.parse_option("intersection_check=false") == ("intersection_check", False)


@pytest.mark.parametrize("name", ["ground-truth", "random", "retrieval"])
def test_builtin_samplers_keep_the_contract(name, capsys):
    assert main(["sampler", "check", name]) == 0, capsys.readouterr().out
    assert not [ln for ln in _lines(capsys) if ln.startswith("FAIL")]


@pytest.mark.slow
def test_layoutenhancer_keeps_the_contract(capsys):
    assert main(["sampler", "check", "layoutenhancer", "--option", "checkpoint=demo-full", "--n", "1"]) == 0, \
        capsys.readouterr().out  # fmt: skip
