"""Rendering several sizes from one scene build: every size's files are the bytes that rendering that
size alone gives, and what the sizes (and the top-down view) share is worked out once."""

from __future__ import annotations

import pytest
from render_helpers import spread_room

from evalkit.render import batch, offscreen
from evalkit.render.batch import RenderOptions, output_paths, render_layout

# 96 px draws with a 256-texel floor texture, 320 px with a 512-texel one: both kinds of size
OPTIONS = RenderOptions(frames=5, sizes=(96, 320), formats=("mp4", "gif"))


def _files(stem, options) -> dict[str, bytes]:
    return {k: p.read_bytes() for k, p in output_paths(stem, options).items()}


def test_both_sizes_from_one_build_are_the_bytes_of_each_size_alone(tmp_path):
    layout = spread_room()
    render_layout(layout, tmp_path / "both", OPTIONS)
    both = _files(tmp_path / "both", OPTIONS)
    small, large = (RenderOptions(frames=5, sizes=(s,), formats=("mp4", "gif")) for s in OPTIONS.sizes)
    render_layout(layout, tmp_path / "small", small)
    render_layout(layout, tmp_path / "large", large)
    alone = {**_files(tmp_path / "small", small), **{f"{k}_320": v for k, v in _files(tmp_path / "large", large).items()
                                                    if k != "top"}}  # fmt: skip
    assert set(both) == {"mp4", "gif", "poster", "mp4_320", "gif_320", "poster_320", "top"} == set(alone)
    for key in both:
        assert both[key] == alone[key], f"{key} differs from rendering its size alone"


def test_the_sizes_share_the_camera_path_and_the_top_view_shares_the_floor_texture(tmp_path, monkeypatch):
    calls = {"orbit": 0, "floor": 0}
    inner, floor = offscreen._orbit_frames, offscreen.Renderer.floor_texture

    def counted_orbit(*a, **k):
        calls["orbit"] += 1
        return inner(*a, **k)

    def counted_floor(self, *a, **k):
        calls["floor"] += 1
        return floor(self, *a, **k)

    monkeypatch.setattr(offscreen, "_orbit_frames", counted_orbit)
    monkeypatch.setattr(offscreen.Renderer, "floor_texture", counted_floor)
    render_layout(spread_room(), tmp_path / "a", OPTIONS)
    # one camera path for both sizes; one floor texture per size, the top view (at 96) reusing its own
    assert calls == {"orbit": 1, "floor": 2}
    render_layout(spread_room(), tmp_path / "b", OPTIONS)  # a new scene works everything out afresh
    assert calls == {"orbit": 2, "floor": 4}


@pytest.mark.parametrize("style", ["shaded", "semantic"])
def test_a_top_view_after_an_orbit_is_the_top_view_alone(style):
    from evalkit.render import scene3d

    scene = scene3d.build_scene(spread_room())
    r = batch.renderer(96)
    for _ in r.orbit(scene, offscreen.Orbit(frames=2), style):
        pass
    after = r.top_down(scene, style)
    alone = r.top_down(scene3d.build_scene(spread_room()), style)  # a scene this renderer has not drawn
    assert (after == alone).all()


def test_a_size_that_divides_a_larger_one_is_its_frames_averaged(tmp_path):
    import numpy as np

    from evalkit.render import encode

    assert batch.drawn_from((256, 512)) == {512: 512, 256: 512}
    assert batch.drawn_from((96, 320)) == {320: 320, 96: 96}
    assert batch.drawn_from((128, 256, 512, 384)) == {512: 512, 384: 384, 256: 512, 128: 384}
    options = RenderOptions(frames=4, sizes=(96, 192), formats=("mp4", "gif"))
    layout = spread_room()
    render_layout(layout, tmp_path / "both", options)
    both = output_paths(tmp_path / "both", options)
    assert all(p.exists() for p in both.values())
    from PIL import Image

    def png(key):
        return np.asarray(Image.open(both[key]).convert("RGB"))

    assert (png("poster") == batch.shrink(png("poster_192"), 2)).all()  # PNG: exact
    large, small = encode.read_video(both["mp4_192"])[0], encode.read_video(both["mp4"])[0]
    assert len(small) == len(large) == 4 and small[0].shape == (96, 96, 3)
    # the 96 px pictures drawn on their own differ at edges only (anti-aliasing)
    alone = RenderOptions(frames=4, sizes=(96,), formats=("mp4",))
    render_layout(layout, tmp_path / "alone", alone)
    a = encode.read_video(output_paths(tmp_path / "alone", alone)["mp4"])[0]
    b = encode.read_video(both["mp4"])[0]
    assert np.abs(np.stack(a).astype(int) - np.stack(b).astype(int)).mean() < 3.0


def test_the_drawn_size_is_drawn_once_for_the_sizes_it_gives(monkeypatch, tmp_path):
    sizes = []
    inner = offscreen.Renderer.orbit

    def counted(self, *a, **k):
        sizes.append(self.width)
        return inner(self, *a, **k)

    monkeypatch.setattr(offscreen.Renderer, "orbit", counted)
    render_layout(spread_room(), tmp_path / "a", RenderOptions(frames=3, sizes=(96, 192)))
    assert sizes == [192]
