"""The ATISS adapter against a stand-in for ATISS's library.

ATISS cannot be installed here (its licence forbids redistribution and no weights exist on this
machine), so these tests define a small stand-in ``scene_synthesis`` package that follows ATISS's
documented API and tensor contract (``build_network`` returning ``(network, train, validate)``,
batch-1 ``generate_boxes``/``complete_scene`` under no_grad, a start token first, an end token
last only when sampled, every value normalised to [-1, 1]) and replays scripted boxes, so every
output can be checked by hand. It is a mock of code that cannot run here, not of evalkit.
"""

from __future__ import annotations

import json
import math
import sys
import textwrap

import numpy as np
import pytest
import torch
from conftest import FACE_LEFT, FACE_UP, L_SHAPE

from baselines import atiss
from evalkit.errors import EvalkitError
from evalkit.layout import Condition, FloorPlan, Object

BEDROOM = ["armchair", "bookshelf", "cabinet", "ceiling_lamp", "chair", "children_cabinet", "coffee_table", "desk",
           "double_bed", "dressing_chair", "dressing_table", "kids_bed", "nightstand", "pendant_lamp", "shelf",
           "single_bed", "sofa", "stool", "table", "tv_stand", "wardrobe"]
STATS = {"bounds_translations": [-3.0, 0.0, -3.0, 3.0, 3.0, 3.0], "bounds_sizes": [0.0, 0.0, 0.0, 2.0, 2.0, 2.0],
         "bounds_angles": [-math.pi, math.pi], "object_types": BEDROOM, "class_frequencies": {}}

STAND_IN = '''
"""Stand-in for ATISS's scene_synthesis.networks (test double; see the test module's docstring)."""
import json, torch

CALLS = []

class Net(torch.nn.Module):
    def __init__(self, n_classes, script):
        super().__init__()
        self.n_classes, self.script, self.calls = n_classes, script, 0
        self.dummy = torch.nn.Linear(1, 1)

    def _boxes(self, items):
        L = len(items)
        b = {"class_labels": torch.zeros(1, L, self.n_classes), "translations": torch.zeros(1, L, 3),
             "sizes": torch.zeros(1, L, 3), "angles": torch.zeros(1, L, 1)}
        for i, (c, t, s, a) in enumerate(items):
            b["class_labels"][0, i, c] = 1
            b["translations"][0, i] = torch.tensor(t); b["sizes"][0, i] = torch.tensor(s)
            b["angles"][0, i, 0] = a
        return b

    def _script(self):
        out = self.script[min(self.calls, len(self.script) - 1)]
        self.calls += 1
        return out

    def _cat(self, *parts):
        return {k: torch.cat([p[k] for p in parts], dim=1) for k in parts[0]}

    def _decoded(self, max_boxes):
        # like ATISS: at most max_boxes decoding steps, the last of them possibly the end token
        return self._boxes(self._script()[:max_boxes])

    def generate_boxes(self, room_mask, max_boxes=32, device="cpu"):
        assert room_mask.shape == (1, 1, 64, 64) and not torch.is_grad_enabled()
        CALLS.append(("generate_boxes", None, room_mask.clone(), max_boxes))
        start = self._boxes([(self.n_classes - 2, [0, 0, 0], [0, 0, 0], 0.0)])
        return self._cat(start, self._decoded(max_boxes))

    def complete_scene(self, boxes, room_mask, max_boxes=100, device="cpu"):
        assert room_mask.shape == (1, 1, 64, 64) and not torch.is_grad_enabled()
        assert boxes["class_labels"].shape[-1] == self.n_classes and boxes["angles"].shape[-1] == 1
        CALLS.append(("complete_scene", {k: v.clone() for k, v in boxes.items()}, room_mask.clone(), max_boxes))
        start = self._boxes([(self.n_classes - 2, [0, 0, 0], [0, 0, 0], 0.0)])
        return self._cat(start, boxes, self._decoded(max_boxes))

def build_network(input_dims, n_classes, config, weight_file=None, device="cpu"):
    assert input_dims == n_classes + 7, (input_dims, n_classes)
    net = Net(n_classes, config["script"])
    if weight_file is not None:
        net.load_state_dict(torch.load(weight_file))
    return net, None, None
'''


@pytest.fixture
def checkout(tmp_path):
    root = tmp_path / "ATISS"
    (root / "scene_synthesis" / "networks").mkdir(parents=True)
    (root / "scene_synthesis" / "__init__.py").write_text("")
    (root / "scene_synthesis" / "networks" / "__init__.py").write_text(textwrap.dedent(STAND_IN))
    yield root
    for name in [m for m in sys.modules if m.startswith("scene_synthesis")]:
        del sys.modules[name]
    while str(root) in sys.path:  # the adapter leaves the checkout on sys.path for ATISS's lazy imports
        sys.path.remove(str(root))


def make_files(tmp_path, classes, script):
    stats = dict(STATS, class_labels=classes + ["start", "end"])
    (tmp_path / "dataset_stats.txt").write_text(json.dumps(stats))
    (tmp_path / "config.yaml").write_text(json.dumps({"network": {"type": "autoregressive"}, "script": script}))
    n = len(classes) + 2
    torch.save({"dummy.weight": torch.full((1, 1), 0.5), "dummy.bias": torch.zeros(1)}, tmp_path / "model.pt")
    return {"config": str(tmp_path / "config.yaml"), "weights": str(tmp_path / "model.pt"),
            "stats": str(tmp_path / "dataset_stats.txt"), "n": n}


def norm(v, lo, hi):
    return 2 * (v - lo) / (hi - lo) - 1


def test_outputs_are_converted_back_by_hand(tmp_path, checkout):
    ci = BEDROOM.index("double_bed")
    # a bed 1 m right of and 0.5 m below (in z) the floor-plan centre, half-extents (0.8, 0.25, 1.0),
    # ATISS angle pi/2: so w = 1.6, h = 0.5, d = 2.0, theta = -pi/2; no end token was sampled
    bed = (ci, [norm(1.0, -3, 3), norm(0.25, 0, 3), norm(-0.5, -3, 3)], [norm(0.8, 0, 2), norm(0.25, 0, 2),
           norm(1.0, 0, 2)], norm(math.pi / 2, -math.pi, math.pi))
    f = make_files(tmp_path, BEDROOM, [[bed]])
    s = atiss.AtissSampler(f["config"], f["weights"], f["stats"], atiss=str(checkout))
    plan = FloorPlan.rectangle(4, 3, cx=10.0, cy=20.0)
    door = Object("door", 12.0, 20.0, 0.9, 0.1, FACE_LEFT)
    [[lay]] = s.sample([Condition("r1", "bedroom", plan, (door,))], 1, seed=0)
    assert lay.objects[0] == door  # fixed objects unchanged
    bed_out = lay.objects[1]
    assert bed_out.category == "bed"
    assert (bed_out.x, bed_out.y) == pytest.approx((11.0, 19.5), abs=1e-5)
    assert (bed_out.w, bed_out.d, bed_out.h) == pytest.approx((1.6, 2.0, 0.5), abs=1e-5)
    assert bed_out.theta == pytest.approx(-math.pi / 2, abs=1e-6)
    assert len(lay.objects) == 2  # nothing dropped from the end without an end token
    assert lay.meta["conditioning"] == "mask"  # stock classes: doors reach the model through the mask only
    assert lay.id == "r1/atiss/00"


def test_end_token_is_dropped_and_start_token_skipped(tmp_path, checkout):
    n = len(BEDROOM) + 2
    chair = (BEDROOM.index("chair"), [0, -1, 0], [0, 0, 0], 0.0)
    end = (n - 1, [0, 0, 0], [0, 0, 0], 0.0)
    f = make_files(tmp_path, BEDROOM, [[chair, chair, end]])
    s = atiss.AtissSampler(f["config"], f["weights"], f["stats"], atiss=str(checkout))
    [[lay]] = s.sample([Condition("r", "bedroom", FloorPlan.rectangle(4, 4), ())], 1, seed=0)
    assert [o.category for o in lay.objects] == ["chair", "chair"]


def test_doors_and_windows_condition_through_complete_scene_and_added_ones_are_resampled(tmp_path, checkout):
    classes = BEDROOM + ["door", "window"]
    ci, wi = classes.index("wardrobe"), classes.index("window")
    wardrobe = (ci, [0.1, 0.2, 0.3], [0.2, 0.5, 0.1], 0.0)
    extra_window = (wi, [0.5, 0.5, 0.5], [0.1, 0.1, 0.1], 0.0)
    # first call adds a wardrobe and then a window; the window is cut and sampling goes on
    f = make_files(tmp_path, classes, [[wardrobe, extra_window, wardrobe], [wardrobe]])
    s = atiss.AtissSampler(f["config"], f["weights"], f["stats"], atiss=str(checkout))
    plan = FloorPlan.rectangle(4, 4)
    door = Object("door", 2.0, 0.5, 0.9, 0.1, FACE_LEFT, h=2.1)
    window = Object("window", 0.0, -2.0, 1.2, 0.1, FACE_UP, h=1.2)
    mod = sys.modules["scene_synthesis.networks"]
    mod.CALLS.clear()
    [[lay]] = s.sample([Condition("r", "bedroom", plan, (door, window))], 1, seed=0)
    assert lay.meta["conditioning"] == "doors_windows+mask" and lay.meta["resampled_openings"] == 1
    assert [c[0] for c in mod.CALLS] == ["complete_scene", "complete_scene"]
    given = mod.CALLS[0][1]
    assert given["class_labels"].shape == (1, 2, len(classes) + 2)
    assert given["class_labels"][0].argmax(-1).tolist() == [classes.index("door"), wi]
    # the second call continues from the doors, windows and the first wardrobe
    assert mod.CALLS[1][1]["class_labels"].shape[1] == 3
    assert [o.category for o in lay.objects] == ["door", "window", "wardrobe_cabinet", "wardrobe_cabinet"]
    assert lay.objects[:2] == (door, window)


def test_max_boxes_is_a_budget_per_layout_when_openings_are_cut(tmp_path, checkout):
    classes = BEDROOM + ["door", "window"]
    wardrobe = (classes.index("wardrobe"), [0.1, 0.2, 0.3], [0.2, 0.5, 0.1], 0.0)
    window = (classes.index("window"), [0.5, 0.5, 0.5], [0.1, 0.1, 0.1], 0.0)
    # every call adds a wardrobe, then a window (cut), then more wardrobes
    f = make_files(tmp_path, classes, [[wardrobe, window, wardrobe, wardrobe]])
    s = atiss.AtissSampler(f["config"], f["weights"], f["stats"], atiss=str(checkout), max_boxes=4)
    door = Object("door", 2.0, 0.5, 0.9, 0.1, FACE_LEFT, h=2.1)
    mod = sys.modules["scene_synthesis.networks"]
    mod.CALLS.clear()
    [[lay]] = s.sample([Condition("r", "bedroom", FloorPlan.rectangle(4, 4), (door,))], 1, seed=0)
    # the remaining budget goes to each call: 4 objects in all, however often a window is cut
    assert [c[3] for c in mod.CALLS] == [4, 3, 2, 1]
    assert [o.category for o in lay.objects] == ["door"] + ["wardrobe_cabinet"] * 4
    assert lay.meta["resampled_openings"] == 3
    # each call continues from the door and the wardrobes kept so far
    assert [c[1]["class_labels"].shape[1] for c in mod.CALLS] == [1, 2, 3, 4]


def test_max_boxes_bounds_a_layout_without_opening_classes(tmp_path, checkout):
    chair = (BEDROOM.index("chair"), [0, -1, 0], [0, 0, 0], 0.0)
    f = make_files(tmp_path, BEDROOM, [[chair] * 40])
    s = atiss.AtissSampler(f["config"], f["weights"], f["stats"], atiss=str(checkout), max_boxes=32)
    mod = sys.modules["scene_synthesis.networks"]
    mod.CALLS.clear()
    [[lay]] = s.sample([Condition("r", "bedroom", FloorPlan.rectangle(4, 4), ())], 1, seed=0)
    assert [(c[0], c[3]) for c in mod.CALLS] == [("generate_boxes", 32)]
    assert len(lay.objects) == 32  # no end token: nothing is lost from the end either


def test_dropped_classes_are_counted(tmp_path, checkout):
    classes = BEDROOM + ["plant"]
    plant = (classes.index("plant"), [0, 0, 0], [0, 0, 0], 0.0)
    chair = (classes.index("chair"), [0, -1, 0], [0, 0, 0], 0.0)
    end = (len(classes) + 1, [0, 0, 0], [0, 0, 0], 0.0)
    f = make_files(tmp_path, classes, [[plant, chair, plant, end]])
    s = atiss.AtissSampler(f["config"], f["weights"], f["stats"], atiss=str(checkout))
    [[lay]] = s.sample([Condition("r", "bedroom", FloorPlan.rectangle(4, 4), ())], 1, seed=0)
    assert [o.category for o in lay.objects] == ["chair"]
    assert lay.meta["dropped_classes"] == {"plant": 2}


def test_round_trip_layout_to_boxes_and_back_is_identity():
    bounds = atiss.Bounds((-3, 0, -3, 3, 3, 3), (0, 0, 0, 2, 2, 2), (-math.pi, math.pi),
                          tuple(BEDROOM + ["door", "window", "start", "end"]))
    codec = atiss.BoxCodec(bounds)
    plan = FloorPlan(((1, 1), (5, 1), (5, 3), (3, 3), (3, 5), (1, 5)))  # L-shaped, off-centre
    rng = np.random.default_rng(0)
    cats = ["bed", "wardrobe_cabinet", "desk", "chair", "stand", "door", "window", "chandelier", "sofa"]
    objs = [Object(c, float(rng.uniform(1.5, 4.5)), float(rng.uniform(1.5, 4.5)), float(rng.uniform(0.3, 2)),
                   float(rng.uniform(0.3, 2)), float(rng.uniform(-math.pi + 1e-3, math.pi)),
                   float(rng.uniform(0.3, 2.5)))
            for c in cats]
    back, unknown = codec.decode(codec.encode(objs, plan), plan)
    assert unknown == []
    for a, b in zip(objs, back, strict=True):
        assert a.category == b.category
        assert np.allclose([a.x, a.y, a.w, a.d, a.theta, a.h], [b.x, b.y, b.w, b.d, b.theta, b.h], atol=1e-5)


def test_room_mask_orientation_and_extent():
    m = atiss.room_mask(L_SHAPE)[0, 0]  # 4 x 4 m, notch where x > 2 and y > 2 (centre (2, 2))
    assert m.shape == (64, 64) and float(m.min()) >= 0 and float(m.max()) <= 1
    assert float(m[16, 16]) == 1.0 and float(m[16, 48]) == 1.0 and float(m[48, 16]) == 1.0
    assert float(m[48, 48]) == 0.0  # row = z (our y) > 0 and column = x > 0: the notch
    assert float(m[32, 60]) == 0.0 and float(m[2, 32]) == 0.0  # beyond the 4 m room, inside 6.2 m
    edge = (2 + 3.1) / 6.2 * 64  # the room's right wall at column 52.6
    assert float(m[16, int(edge) - 2]) == 1.0 and float(m[16, int(edge) + 2]) == 0.0


def test_same_seed_same_layouts_and_registered(tmp_path, checkout):
    from evalkit import samplers

    chair = (BEDROOM.index("chair"), [0, -1, 0], [0, 0, 0], 0.0)
    f = make_files(tmp_path, BEDROOM, [[chair]])
    s = samplers.build("atiss", {"config": f["config"], "weights": f["weights"], "stats": f["stats"],
                                 "atiss": str(checkout)})
    cond = Condition("r", "bedroom", FloorPlan.rectangle(4, 4), ())
    a, b = s.sample([cond], 3, seed=5), s.sample([cond], 3, seed=5)
    assert [lay.objects for lay in a[0]] == [lay.objects for lay in b[0]]
    assert [lay.meta["variation_seed"] for lay in a[0]] == [lay.meta["variation_seed"] for lay in b[0]]


def test_missing_pieces_give_one_clear_line(tmp_path, checkout):
    f = make_files(tmp_path, BEDROOM, [[]])
    with pytest.raises(EvalkitError, match=r"ATISS weights file not found: .*nope.pt"):
        atiss.AtissSampler(f["config"], str(tmp_path / "nope.pt"), f["stats"], atiss=str(checkout))
    with pytest.raises(EvalkitError, match="is not an ATISS checkout"):
        atiss.AtissSampler(f["config"], f["weights"], f["stats"], atiss=str(tmp_path))
    with pytest.raises(EvalkitError, match=r"ATISS cannot be imported .*set `atiss = "):
        atiss.AtissSampler(f["config"], f["weights"], f["stats"])
    (tmp_path / "bad_stats.txt").write_text("{}")
    with pytest.raises(EvalkitError, match="missing 'bounds_translations'"):
        atiss.AtissSampler(f["config"], f["weights"], str(tmp_path / "bad_stats.txt"), atiss=str(checkout))


def test_the_adapter_keeps_the_sampler_contract(tmp_path, checkout, capsys):
    from evalkit.cli import main

    # the stand-in's chair at the floor-plan centre, which lies inside each of the check's rooms
    chair = (BEDROOM.index("chair"), [0, -1, 0], [0, 0, 0], 0.0)
    f = make_files(tmp_path, BEDROOM, [[chair, chair]])
    opts = [a for k in ("config", "weights", "stats") for a in ("--option", f"{k}={json.dumps(f[k])}")]
    assert main(["sampler", "check", "atiss", *opts, "--option", f"atiss={json.dumps(str(checkout))}"]) == 0
    out = capsys.readouterr().out
    assert "atiss: the sampler keeps the contract" in out and "FAIL" not in out
