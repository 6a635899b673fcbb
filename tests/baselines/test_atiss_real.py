"""The ATISS adapter on ATISS's real network (random weights), where a user has ATISS.

Set ``EVALKIT_ATISS`` to an ATISS checkout (the folder holding ``scene_synthesis/``) and run this
file with a Python that imports it (torch, torchvision, pytorch-fast-transformers, pyyaml); it is
skipped otherwise. The stock bedroom network is built from the checkout's own
``config/bedrooms_config.yaml``, once with ATISS's 21 bedroom classes and once with door and window
classes added (the variant the paper's study retrained), its weights saved as a user's would be.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import pytest
import torch

from baselines import atiss
from evalkit.layout import Condition, FloorPlan, Object

CHECKOUT = os.environ.get("EVALKIT_ATISS")
BEDROOM = ["armchair", "bookshelf", "cabinet", "ceiling_lamp", "chair", "children_cabinet", "coffee_table", "desk",
           "double_bed", "dressing_chair", "dressing_table", "kids_bed", "nightstand", "pendant_lamp", "shelf",
           "single_bed", "sofa", "stool", "table", "tv_stand", "wardrobe"]  # fmt: skip


def _networks():
    if not CHECKOUT:
        pytest.skip("needs ATISS: set EVALKIT_ATISS to an ATISS checkout (and run with a Python that imports it)")
    if not (Path(CHECKOUT) / "scene_synthesis").is_dir():
        pytest.fail(f"EVALKIT_ATISS={CHECKOUT} holds no scene_synthesis/")
    sys.path.insert(0, CHECKOUT)
    try:
        import scene_synthesis.networks as networks
    except ImportError as exc:
        pytest.skip(f"ATISS at {CHECKOUT} does not import in this Python ({exc})")
    return networks


@pytest.fixture(params=["stock", "with_openings"])
def real_atiss(request, tmp_path):
    networks = _networks()
    import yaml

    classes = BEDROOM + (["door", "window"] if request.param == "with_openings" else []) + ["start", "end"]
    config = Path(CHECKOUT) / "config" / "bedrooms_config.yaml"
    torch.manual_seed(0)
    net, _, _ = networks.build_network(len(classes) + 7, len(classes), yaml.safe_load(config.read_text()))
    if request.param == "with_openings":  # random weights that often add a door or window, to be cut
        with torch.no_grad():
            net.hidden2output.class_layer.bias[[classes.index("door"), classes.index("window")]] += 3.0
    torch.save(net.state_dict(), tmp_path / "model.pt")
    stats = {"bounds_translations": [-2.8, 0.0, -2.8, 2.8, 3.0, 2.8], "bounds_sizes": [0.03, 0.02, 0.02, 2.5, 1.3, 1.3],
             "bounds_angles": [-math.pi, math.pi], "class_labels": classes, "object_types": classes[:-2],
             "class_frequencies": {c: 1 / (len(classes) - 2) for c in classes[:-2]}}  # fmt: skip
    (tmp_path / "dataset_stats.txt").write_text(json.dumps(stats))
    return request.param, dict(config=str(config), weights=str(tmp_path / "model.pt"),
                               stats=str(tmp_path / "dataset_stats.txt"), atiss=CHECKOUT)  # fmt: skip


def test_never_more_than_max_boxes_objects_on_the_real_network(real_atiss):
    kind, files = real_atiss
    sampler = atiss.AtissSampler(**files, max_boxes=4, max_attempts=6)
    plan = FloorPlan.rectangle(4.0, 3.5)
    door = Object("door", 2.0, 0.5, 0.9, 0.1, math.pi / 2, h=2.1)
    window = Object("window", 0.0, -1.75, 1.2, 0.1, 0.0, h=1.2)
    cond = Condition("r", "bedroom", plan, (door, window))
    layouts = sampler.sample([cond], 6, seed=3)[0]
    resampled = 0
    for lay in layouts:
        assert lay.objects[:2] == (door, window)
        made = lay.objects[2:]
        assert len(made) <= 4, (kind, [o.category for o in made])
        assert all(o.category not in ("door", "window") for o in made)
        resampled += lay.meta["resampled_openings"]
    assert lay.meta["conditioning"] == ("doors_windows+mask" if kind == "with_openings" else "mask")
    if kind == "with_openings":
        assert resampled > 0  # the cut-and-continue path ran on the real network
