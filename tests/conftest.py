"""Shared helpers: small layouts written out by hand."""

from __future__ import annotations

import math

import pytest
import torch

from evalkit.layout import FloorPlan, Layout, Object, to_batch

PI = math.pi
# theta for an object whose front faces +y, -y, +x, -x
FACE_UP, FACE_DOWN, FACE_RIGHT, FACE_LEFT = 0.0, PI, -PI / 2, PI / 2


def room(*objects: Object, plan: FloorPlan | None = None, id: str = "room") -> Layout:
    return Layout(id, "bedroom", plan or FloorPlan.rectangle(6, 6), tuple(objects))


def batch64(*layouts: Layout):
    return to_batch(list(layouts), dtype=torch.float64)


L_SHAPE = FloorPlan(((0, 0), (4, 0), (4, 2), (2, 2), (2, 4), (0, 4)))


@pytest.fixture(autouse=True, scope="session")
def _user_cache(tmp_path_factory):
    """Networks converted for OpenVINO go to a cache of the session's, not the user's."""
    import os

    old = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("user-cache"))
    yield
    if old is None:
        os.environ.pop("XDG_CACHE_HOME", None)
    else:
        os.environ["XDG_CACHE_HOME"] = old


@pytest.fixture
def l_shape() -> FloorPlan:
    return L_SHAPE
