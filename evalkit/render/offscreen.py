"""Offscreen rendering of 3D scenes with pyrender through EGL: orbit animations whose camera-side
walls are cut away frame by frame, and orthographic top-down views.

Speed decides the look: lighting (a key and a fill light, a sky/ground ambient term and contact
darkening near the floor) is baked into vertex colours once per scene and frames are drawn unlit
(pyrender's flat shader), several times faster on Mesa's llvmpipe than its lit shader; shadows are
a soft texture on the floor, made by one extra draw of the furniture flattened along the key light
and blurred. Only the camera pose and the walls' visibility change between frames, and a frame is
one draw of one primitive (floor, furniture and that frame's walls), read back colour only.

The same code renders on Mesa (CPU) and on an NVIDIA GPU: both come through EGL.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from evalkit.errors import EvalkitError
from evalkit.render.furniture import Soup
from evalkit.render.scene3d import WALL_THICKNESS, Scene3D

EGL_HINT = "offscreen rendering needs EGL and Mesa: apt-get install libgl1 libegl1 libegl-mesa0 libgl1-mesa-dri"
PIP_HINT = "3D rendering needs pyrender and trimesh: pip install 'evalkit[render]'"
_PY_PACKAGES = {"pyrender", "trimesh", "OpenGL", "PIL", "imageio", "imageio_ffmpeg", "scipy", "pyglet", "freetype"}

# Lighting, fixed in the world so the room keeps its light while the camera goes round.
KEY_LIGHT = (120.0, 55.0)  # azimuth, elevation in degrees: the direction towards the light
FILL_LIGHT = (-60.0, 35.0)
KEY, FILL, SKY, GROUND = 0.55, 0.18, 0.50, 0.22  # linear intensities
CONTACT = (0.30, 0.08)  # darkening at the floor and its fall-off height (m)
SHADOW_STRENGTH = 0.5  # floor light under full shadow: 1 - this
SHADOW_BLUR = 0.05  # m (Gaussian sigma of the soft shadow)
WALL_AO = (0.22, 0.12)  # floor darkening at the foot of a wall, fall-off distance (m)
BACKGROUND = (0.94, 0.945, 0.95)
SEMANTIC_FLOOR = (0.90, 0.90, 0.90)
SEMANTIC_WALL = (0.25, 0.25, 0.25)
SEMANTIC_BACKGROUND = (1.0, 1.0, 1.0)
STYLES = ("shaded", "semantic")


def gl():
    """pyrender, imported for offscreen EGL rendering; a missing library is one clear line."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if not hasattr(np, "infty"):  # numpy 2 removed it; pyrender still uses it
        np.infty = np.inf
    try:
        import pyrender
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] in _PY_PACKAGES:
            raise EvalkitError(PIP_HINT) from None
        raise
    except (ImportError, OSError) as exc:
        raise EvalkitError(f"{EGL_HINT} ({_first_line(exc)})") from None
    return pyrender


def _first_line(exc: BaseException) -> str:
    text = str(exc.args[0] if len(exc.args) == 1 else ", ".join(str(a) for a in exc.args[:2])) or type(exc).__name__
    return text.splitlines()[0][:160]


def _direction(azimuth: float, elevation: float) -> np.ndarray:
    a, e = math.radians(azimuth), math.radians(elevation)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


_KEY_DIR = _direction(*KEY_LIGHT)
_FILL_DIR = _direction(*FILL_LIGHT)


def light(normals: np.ndarray, heights: np.ndarray, contact: bool = True) -> np.ndarray:
    """Linear light arriving at surfaces with these normals ``(N, 3)`` at these heights ``(N,)``."""
    nz = normals[:, 2]
    out = (SKY + GROUND) / 2 + (SKY - GROUND) / 2 * nz
    out = out + KEY * np.maximum(normals @ _KEY_DIR.astype(normals.dtype), 0.0)
    out = out + FILL * np.maximum(normals @ _FILL_DIR.astype(normals.dtype), 0.0)
    if contact:
        out = out * (1.0 - CONTACT[0] * np.exp(-np.maximum(heights, 0.0) / CONTACT[1]))
    return out


def vertex_colors(soup: Soup, style: str) -> np.ndarray:
    """``(N, 4)`` float colours the flat shader draws: baked lighting or plain category colours.

    Lighting multiplies linear albedo; with sRGB taken as a 2.2 power, sRGB(albedo x light) is the
    sRGB albedo times light^(1/2.2), which saves converting every vertex colour both ways."""
    n = len(soup)
    if style == "semantic":
        out = np.empty((n, 4), np.float32)
        out[:, :3] = semantic_color(soup.tag)
        out[:, 3] = 1.0
        return out
    lit = light(soup.normals, soup.positions[:, 2])
    glow = soup.glow
    gain = np.power(lit * (1 - glow) + 1.15 * glow, 1 / 2.2, dtype=np.float32)
    out = np.empty((n, 4), np.float32)
    if soup.texture is not None:  # the texture holds the albedo; the vertex colour carries the light
        out[:, :3] = np.minimum(gain, 1.0)[:, None]
    else:
        out[:, :3] = np.minimum(soup.colors[:, :3] * gain[:, None], 1.0)
    out[:, 3] = soup.colors[:, 3]
    return out


def semantic_color(tag: str) -> tuple[float, float, float]:
    from evalkit.plot import CATEGORY_COLORS

    if tag == "floor":
        return SEMANTIC_FLOOR
    if tag == "wall":
        return SEMANTIC_WALL
    return tuple(CATEGORY_COLORS[tag])


# ----------------------------------------------------------------------------------------------
# Cameras


@dataclass(frozen=True)
class Orbit:
    """A camera going once round the room: ``frames`` views, ``elevation`` degrees above the
    horizon, vertical field of view ``fov`` degrees, first view from ``start`` degrees (azimuth of
    the camera around the room centre; -90 = from -y, looking towards +y), walls between the camera
    and the room cut away when ``cutaway``. The distance is the least that keeps the room in view
    (inside ``margin`` of the frame) at every angle."""

    frames: int = 36
    elevation: float = 45.0
    fov: float = 35.0
    start: float = -90.0
    cutaway: bool = True
    margin: float = 0.92

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise EvalkitError(f"orbit frames must be at least 1, got {self.frames}")
        if not 5.0 <= self.elevation <= 90.0:
            raise EvalkitError(f"orbit elevation must be within 5..90 degrees, got {self.elevation}")
        if not 10.0 <= self.fov <= 120.0:
            raise EvalkitError(f"orbit fov must be within 10..120 degrees, got {self.fov}")


@dataclass(frozen=True)
class Frame:
    """One camera: ``pose`` camera-to-world 4x4 (pyrender/OpenGL: looks along its -z), ``hidden``
    one flag per wall (cut away in this frame)."""

    pose: np.ndarray
    azimuth: float
    hidden: np.ndarray


def look_at_many(eyes: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``(F, 4, 4)`` camera-to-world poses at ``eyes`` ``(F, 3)`` looking at ``target``, z up (none
    may look straight down)."""
    f = np.asarray(target, float) - eyes
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    u = np.cross(r, f)
    poses = np.tile(np.eye(4), (len(eyes), 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2], poses[:, :3, 3] = r, u, -f, eyes
    return poses


def look_at(eye: np.ndarray, target: np.ndarray, up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose at ``eye`` looking at ``target``."""
    f = np.asarray(target, float) - np.asarray(eye, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-9:  # looking straight down: any horizontal right vector
        r = np.array([1.0, 0.0, 0.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = r, u, -f, eye
    return pose


def project(points: np.ndarray, pose: np.ndarray, fov: float, width: int, height: int) -> np.ndarray:
    """Pixel coordinates ``(N, 2)`` (column, row; row 0 at the top) of world ``points`` ``(N, 3)`` seen
    by a perspective camera with vertical field of view ``fov`` degrees; NaN behind the camera."""
    pc = (np.asarray(points, float) - pose[:3, 3]) @ pose[:3, :3]
    depth = -pc[:, 2]
    t = math.tan(math.radians(fov) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = pc[:, 0] / depth / (t * width / height)
        yn = pc[:, 1] / depth / t
    out = np.column_stack([(xn + 1) / 2 * width, (1 - yn) / 2 * height])
    out[depth <= 0] = np.nan
    return out


def _fit_points(scene: Scene3D) -> tuple[np.ndarray, list[np.ndarray]]:
    """Points the view must hold: always the floor outline and the objects' box corners; per wall,
    its top edge (while it stands)."""
    verts = np.asarray(scene.layout.floor_plan.vertices, float)
    always = [np.column_stack([verts, np.zeros(len(verts))]), _object_corners(scene)]
    tops = [np.array([[*w.p0, scene.wall_height], [*w.p1, scene.wall_height]]) for w in scene.walls]
    return np.concatenate(always), tops


def _object_corners(scene: Scene3D, shrink: float = 0.0) -> np.ndarray:
    """Corners of every object's axis-aligned box (pulled ``shrink`` metres towards its centre)."""
    out = [np.zeros((0, 3))]
    for p in scene.objects:
        pos = np.concatenate([s.positions for s in p.soups if len(s)])
        lo, hi = pos.min(0), pos.max(0)
        mid = (lo + hi) / 2
        lo, hi = np.minimum(lo + shrink, mid), np.maximum(hi - shrink, mid)
        out.append(np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]))
    return np.concatenate(out)


def room_samples(scene: Scene3D, spacing: float = 0.25) -> np.ndarray:
    """``(Q, 3)`` points that stand for the room's contents: a grid over the floor (inside the plan)
    and the corners of every object's box, pulled slightly inwards."""
    from matplotlib.path import Path as MplPath

    verts = np.asarray(scene.layout.floor_plan.vertices, float)
    xmin, ymin, xmax, ymax = scene.layout.floor_plan.bounds
    xs = np.arange(xmin + spacing / 2, xmax, spacing)
    ys = np.arange(ymin + spacing / 2, ymax, spacing)
    X, Y = np.meshgrid(xs, ys)
    grid = np.column_stack([X.ravel(), Y.ravel()])
    path = MplPath(verts)
    grid = grid[path.contains_points(grid)]
    floor = np.column_stack([grid, np.zeros(len(grid))])
    objs = _object_corners(scene, shrink=0.03)
    # what pokes through a wall is not the room: a wall need not fall for it
    objs = objs[path.contains_points(objs[:, :2])] if len(objs) else objs
    return np.concatenate([floor, objs])


def occluding_walls(eyes: np.ndarray, scene: Scene3D, samples: np.ndarray | None = None) -> np.ndarray:
    """``(F, W)`` bool: wall w stands between camera f (``eyes`` ``(F, 3)``) and some point of the room
    (:func:`room_samples`): the line of sight to the point crosses the wall's line segment, more than
    5 cm before the point, below the wall's top."""
    q = room_samples(scene) if samples is None else samples
    p0 = np.array([w.p0 for w in scene.walls])[None, :, None, :]  # (1, W, 1, 2)
    ab = np.array([w.p1 - w.p0 for w in scene.walls])[None, :, None, :]
    e = eyes[:, None, None, :2]  # (F, 1, 1, 2)
    d = q[None, None, :, :2] - e  # (F, 1, Q, 2)

    def cross(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    denom = cross(d, ab)
    ae = p0 - e
    with np.errstate(divide="ignore", invalid="ignore"):
        s = cross(ae, ab) / denom  # along the sight line, 0 at the eye, 1 at the point
        t = cross(ae, d) / denom  # along the wall
        dist = np.linalg.norm(d, axis=-1)
        crossing = (np.abs(denom) > 1e-12) & (t >= 0) & (t <= 1) & (s > 0) & (s < 1 - 0.05 / dist)
        z_cross = eyes[:, None, None, 2] + (q[None, None, :, 2] - eyes[:, None, None, 2]) * s
    return np.any(crossing & (z_cross < scene.wall_height), axis=2)


_LAST_ORBIT: tuple | None = None  # (scene, orbit, aspect, frames): the sizes of one scene share it


def orbit_frames(scene: Scene3D, orbit: Orbit = Orbit(), aspect: float = 1.0) -> list[Frame]:
    """The orbit's cameras and, per frame, which walls are cut away: every wall that stands between
    the camera and some part of the room (:func:`occluding_walls`; for a convex room, the walls
    whose outer side faces the camera; in an L-shaped room also an inner corner's wall that hides
    the far arm), so no wall ever hides the room. The last scene's frames are kept, so the second
    size of a rendering takes them instead of working them out again."""
    global _LAST_ORBIT
    last = _LAST_ORBIT
    if last is not None and last[0] is scene and last[1] == orbit and last[2] == aspect:
        return list(last[3])
    frames = _orbit_frames(scene, orbit, aspect)
    _LAST_ORBIT = (scene, orbit, aspect, tuple(frames))
    return frames


def _orbit_frames(scene: Scene3D, orbit: Orbit, aspect: float) -> list[Frame]:
    cx, cy = scene.center
    target = np.array([cx, cy, 0.3 * scene.wall_height])
    el = math.radians(orbit.elevation)
    azimuths = [orbit.start + 360.0 * k / orbit.frames for k in range(orbit.frames)]
    dirs = np.array([[math.cos(el) * math.cos(math.radians(a)), math.cos(el) * math.sin(math.radians(a)), math.sin(el)]
                     for a in azimuths])  # fmt: skip
    always, tops = _fit_points(scene)
    samples = room_samples(scene)
    t = math.tan(math.radians(orbit.fov) / 2)
    # In camera f's frame a point p sits at R_f^T (p - target) - (0, 0, D): the rotation does not
    # depend on the distance D, so the least D that frames a set of points has a closed form.
    if orbit.elevation >= 89.99:  # straight down: keep +y up in the picture
        rots = np.stack([look_at(target + dirs[f], target)[:3, :3] for f in range(orbit.frames)])
    else:
        rots = look_at_many(target + dirs, target)[:, :3, :3]  # (F, 3, 3)
    pts = np.concatenate([always, *tops]) - target
    owner = np.concatenate([np.full(len(always), -1), *[np.full(len(tp), w) for w, tp in enumerate(tops)]])
    q = np.einsum("mk,fkj->fmj", pts, rots)  # (F, M, 3) camera coordinates at D = 0
    spread = np.maximum(np.abs(q[..., 0]) / (t * aspect * orbit.margin), np.abs(q[..., 1]) / (t * orbit.margin))
    need = q[..., 2] + spread
    need = np.maximum(need, q[..., 2] + 0.1)

    def hidden_at(dist: float) -> np.ndarray:  # (F, W) bool
        if not orbit.cutaway:
            return np.zeros((orbit.frames, len(scene.walls)), dtype=bool)
        return occluding_walls(target + dist * dirs, scene, samples)

    def distance(hid: np.ndarray) -> float:
        shown = np.ones((orbit.frames, len(owner)), dtype=bool)
        mask = owner >= 0
        shown[:, mask] = ~hid[:, owner[mask]]
        return float(np.max(np.where(shown, need, -np.inf)))

    dist = distance(np.zeros((orbit.frames, len(scene.walls)), dtype=bool))  # every wall standing
    hid = hidden_at(dist)
    for _ in range(4):  # the cut walls let the camera come closer, where it may cut other walls
        closer = distance(hid)
        if closer >= dist - 1e-6:
            break
        hid_closer = hidden_at(closer)
        if distance(hid_closer) > closer + 1e-6:
            break  # a wall that stands there would leave the frame: stay
        dist, hid = closer, hid_closer
    poses = np.stack([look_at(target + dist * d, target) for d in dirs]) if orbit.elevation >= 89.99 else \
        look_at_many(target + dist * dirs, target)  # fmt: skip
    return [Frame(poses[f], azimuths[f], hid[f]) for f in range(orbit.frames)]


@dataclass(frozen=True)
class TopView:
    """An orthographic view straight down: the square ``center ± half`` (metres) fills the image."""

    center: tuple[float, float]
    half: float
    width: int
    height: int

    def pixels(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(N, 2)`` (column, row) of floor points ``(N, 2)``."""
        p = np.asarray(points, float)
        hx, hy = self.half * max(self.width / self.height, 1.0), self.half * max(self.height / self.width, 1.0)
        col = (p[:, 0] - (self.center[0] - hx)) / (2 * hx) * self.width
        row = ((self.center[1] + hy) - p[:, 1]) / (2 * hy) * self.height
        return np.column_stack([col, row])


def top_view(scene: Scene3D, width: int, height: int, extent: float | None = None, margin: float = 0.15) -> TopView:
    """The top-down view of ``scene``: ``extent`` metres across (the room's size plus ``margin`` on
    each side when ``None``)."""
    if extent is None:
        xmin, ymin, xmax, ymax = scene.layout.floor_plan.bounds
        half = max(xmax - xmin, ymax - ymin) / 2 + WALL_THICKNESS + margin
    else:
        half = extent / 2
    return TopView(scene.center, half, width, height)


# ----------------------------------------------------------------------------------------------
# Renderer


class _Prepared:
    """A scene uploaded for drawing: the pyrender scene, its camera node, and one mesh per pattern
    of cut-away walls (a tuple of flags): a frame shows one mesh and hides the last one, and the
    mesh holds the floor, the furniture and the walls as a single primitive — pyrender spends
    about a millisecond of Python per primitive per frame, as much as llvmpipe spends drawing."""

    def __init__(self, scene, camera_node, patterns: dict[tuple[bool, ...], object]):
        self.scene, self.camera_node, self.patterns = scene, camera_node, patterns
        self.shown: tuple[bool, ...] | None = None

    def show(self, pattern: tuple[bool, ...]) -> None:
        if pattern == self.shown:
            return
        for key, mesh in self.patterns.items():
            mesh.is_visible = key == pattern
        self.shown = pattern


WHITE_BAND = 8  # texel rows of white under the floor texture, sampled by every untextured vertex


class Renderer:
    """One offscreen GL context of ``width`` x ``height`` pixels; reuse it for many scenes (a worker
    keeps one, see :func:`evalkit.executor.worker_state`). It belongs to the thread that made it:
    pyrender's EGL context stays current there (its ``make_uncurrent`` does nothing)."""

    def __init__(self, width: int, height: int | None = None):
        self.width, self.height = int(width), int(height or width)
        self.thread = threading.get_ident()
        pyrender = gl()
        self._pr = pyrender
        try:
            self._r = pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as exc:  # EGL display/context creation fails in many library-specific ways
            raise EvalkitError(f"{EGL_HINT} ({_first_line(exc)})") from None
        self.color_only = _read_color_only(self._r)
        self._direct = _direct_draw(self._r)
        self._floor: tuple[Scene3D, np.ndarray] | None = None  # the last scene's floor texture

    def close(self) -> None:
        if getattr(self, "_r", None) is not None:
            self._r.delete()
            self._r = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- building pyrender scenes

    def _prepare(self, scene: Scene3D, style: str, camera, patterns: Sequence[tuple[bool, ...]] = ()) -> _Prepared:
        """The pyrender scene of ``scene``; ``patterns``: the cut-away patterns (a flag per wall) the
        frames will use (none: every wall standing).

        Everything untextured is one primitive per pattern. In the shaded style it samples one
        texture: the floor's, with a white band below it where every other vertex points (its
        colour is the vertex colour), so the floor and the rest need no separate draw. Glass is
        drawn opaque, tinted: seen from above a window shows the empty world outside, not a view."""
        if style not in STYLES:
            raise EvalkitError(f"unknown render style {style!r}; known: {', '.join(STYLES)}")
        pr = self._pr
        shaded = style == "shaded"
        tex = None
        if shaded:
            # the orbit and the top-down view of one scene at this size share one floor texture
            if self._floor is None or self._floor[0] is not scene:
                self._floor = (scene, self.floor_texture(scene))
            img = self._floor[1]
            size = img.shape[0]
            img = np.concatenate([img, np.full((WHITE_BAND, size, 3), 255, np.uint8)])
            tex = pr.Texture(source=img, source_channels="RGB")
            rows = size + WHITE_BAND  # pyrender uploads row 0 at v = 1: the band is at the bottom
            white_uv = np.array([0.5, WHITE_BAND / 2 / rows], np.float32)
            v_scale, v_off = size / rows, WHITE_BAND / rows

        def arrays(soups: Sequence[Soup]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
            soups = [x for x in soups if len(x) and x.texture is None]
            if not soups:
                return np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32), None
            pos = np.concatenate([x.positions for x in soups])
            cols = []
            uvs = []
            for x in soups:
                if x.tag == "floor" and shaded:  # the floor's light is in its texture
                    cols.append(np.ones((len(x), 4), np.float32))
                    uvs.append(np.column_stack([x.uv[:, 0], x.uv[:, 1] * v_scale + v_off]).astype(np.float32))
                else:
                    c = vertex_colors(x, style)
                    c[:, 3] = 1.0
                    cols.append(c)
                    if shaded:
                        uvs.append(np.broadcast_to(white_uv, (len(x), 2)))
            return pos, np.concatenate(cols), (np.concatenate(uvs) if shaded else None)

        static = arrays([scene.floor] + [x for p in scene.objects for x in p.soups])
        full = [arrays(w.full) for w in scene.walls]
        stub = [arrays(w.stub) for w in scene.walls]
        mat = pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], baseColorTexture=tex)
        bg = SEMANTIC_BACKGROUND if style == "semantic" else BACKGROUND
        ps = pr.Scene(bg_color=[*bg, 1.0], ambient_light=[1.0, 1.0, 1.0])
        meshes = {}
        for pattern in dict.fromkeys(tuple(bool(h) for h in p) for p in (patterns or [(False,) * len(scene.walls)])):
            parts = [static] + [stub[i] if hide else full[i] for i, hide in enumerate(pattern)]
            parts = [a for a in parts if len(a[0])]
            uv = np.concatenate([a[2] for a in parts]) if shaded else None
            prim = pr.Primitive(positions=np.concatenate([a[0] for a in parts]),
                                color_0=np.concatenate([a[1] for a in parts]), texcoord_0=uv, material=mat)  # fmt: skip
            meshes[pattern] = pr.Mesh([prim], is_visible=False)
            ps.add(meshes[pattern])
        textured = [x for p in scene.objects for x in p.soups if len(x) and x.texture is not None]
        for x in textured:  # 3D-FUTURE models with their own textures
            col = vertex_colors(x, style)
            if style == "semantic":
                m = pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=True)
                ps.add(pr.Mesh([pr.Primitive(positions=x.positions, color_0=col, material=m)]))
            else:
                t = pr.Texture(source=x.texture, source_channels="RGBA" if x.texture.shape[-1] == 4 else "RGB")
                m = pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], baseColorTexture=t,
                                                 doubleSided=True)  # fmt: skip
                ps.add(pr.Mesh([pr.Primitive(positions=x.positions, color_0=col, texcoord_0=x.uv, material=m)]))
        node = ps.add(camera, pose=np.eye(4))
        return _Prepared(ps, node, meshes)

    def _render(self, ps) -> np.ndarray:
        if threading.get_ident() != self.thread:
            raise RuntimeError("a Renderer draws only in the thread that made it (its EGL context is current there)")
        if self._direct is None:
            color, _ = self._r.render(ps, flags=self._pr.RenderFlags.FLAT)
        else:
            color, _ = self._direct(ps, self._pr.RenderFlags.FLAT | self._pr.RenderFlags.OFFSCREEN)
        return color

    # -- the floor's soft shadows

    def floor_texture(self, scene: Scene3D, size: int | None = None) -> np.ndarray:
        """``(size, size, 3)`` uint8: floor boards, lit from above, darkened at the foot of the walls
        and by the furniture's soft shadows; row 0 is the top (+y) edge of ``scene.floor_square``."""
        from PIL import Image
        from scipy.ndimage import gaussian_filter

        size = size or (256 if max(self.width, self.height) <= 256 else 512)
        pr = self._pr
        cx, cy, half = scene.floor_square
        k = _direction(*KEY_LIGHT)
        cast, contact = [], []
        for p in scene.objects:
            if p.category == "chandelier":  # the light source itself casts no shadow
                continue
            for s in p.soups:
                if not len(s) or s.transparent:
                    continue
                # along the key light onto the floor (the cast shadow) and straight down (contact)
                sheared = s.positions - s.positions[:, 2:3] * (k / k[2]).astype(np.float32)
                flat = s.positions.copy()
                sheared[:, 2], flat[:, 2] = 0.02, 0.01
                cast.append(sheared)
                contact.append(flat)
        texel = 2 * half / size
        low = max(size // 2, 16)  # light and shadow are smooth: work them out at half resolution
        low_texel = 2 * half / low
        if cast:
            ps = pr.Scene(bg_color=[1.0, 1.0, 1.0, 1.0])
            for pts, value in ((np.concatenate(cast), 0.0), (np.concatenate(contact), 0.45)):
                col = np.tile(np.array([value, value, value, 1.0], np.float32), (len(pts), 1))
                mat = pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=True)
                ps.add(pr.Mesh([pr.Primitive(positions=pts, color_0=col, material=mat)]))
            ps.add(pr.OrthographicCamera(xmag=half, ymag=half, znear=0.5, zfar=20.0),
                   pose=np.array([[1, 0, 0, cx], [0, 1, 0, cy], [0, 0, 1, 5.0], [0, 0, 0, 1]], float))  # fmt: skip
            img = self._render(ps)[:, :, 0]
            img = np.asarray(Image.fromarray(img).resize((low, low), Image.BILINEAR), np.float32) * (1 / 255)
            shade = gaussian_filter(img, sigma=SHADOW_BLUR / low_texel, mode="nearest")
            factor = 1.0 - SHADOW_STRENGTH * (1.0 - shade)
        else:
            factor = np.ones((low, low), np.float32)

        def grid(n: int, step: float) -> tuple[np.ndarray, np.ndarray]:
            i = np.arange(n, dtype=np.float32) + 0.5
            return (cx - half + i * step).astype(np.float32), (cy + half - i * step).astype(np.float32)

        lx, ly = grid(low, low_texel)
        factor *= 1.0 - WALL_AO[0] * np.exp(-_edge_distance(scene, lx, ly) / WALL_AO[1])
        up = float(light(np.array([[0.0, 0.0, 1.0]]), np.array([1.0]), contact=False)[0])
        # sRGB of (linear albedo x light), with the gamma applied to the light alone (2.2 power)
        gain = np.power(np.clip(factor * up, 0.0, None), 1 / 2.2).astype(np.float32)
        if low != size:
            gain = np.asarray(Image.fromarray(gain, mode="F").resize((size, size), Image.BILINEAR))
        xs, ys = grid(size, texel)
        rgb = _boards(xs, ys) * gain[..., None]
        return np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8)

    # -- public drawing

    def orbit(self, scene: Scene3D, orbit: Orbit = Orbit(), style: str = "shaded") -> Iterator[np.ndarray]:
        """The orbit's frames, ``(height, width, 3)`` uint8 each, as they are drawn."""
        frames = orbit_frames(scene, orbit, self.width / self.height)
        cam = self._pr.PerspectiveCamera(yfov=math.radians(orbit.fov), znear=0.05,
                                         aspectRatio=self.width / self.height)  # fmt: skip
        prep = self._prepare(scene, style, cam, [tuple(f.hidden) for f in frames])
        for f in frames:
            prep.show(tuple(bool(h) for h in f.hidden))
            prep.scene.set_pose(prep.camera_node, f.pose)
            yield self._render(prep.scene)

    def top_down(self, scene: Scene3D, style: str = "shaded", extent: float | None = None) -> np.ndarray:
        """The orthographic view straight down (every wall standing), ``(height, width, 3)`` uint8;
        :func:`top_view` maps floor points to its pixels."""
        view = top_view(scene, self.width, self.height, extent)
        hx = view.half * max(self.width / self.height, 1.0)
        hy = view.half * max(self.height / self.width, 1.0)
        cam = self._pr.OrthographicCamera(xmag=hx, ymag=hy, znear=0.1, zfar=scene.wall_height + 20.0)
        prep = self._prepare(scene, style, cam)
        prep.show((False,) * len(scene.walls))
        pose = np.eye(4)
        pose[:3, 3] = [view.center[0], view.center[1], scene.wall_height + 10.0]
        prep.scene.set_pose(prep.camera_node, pose)
        return self._render(prep.scene)


def _read_color_only(offscreen) -> bool:
    """Make this renderer read back colour only. pyrender's ``render`` also reads the depth buffer
    and converts it to metres: about a third of a 256x256 frame's time on llvmpipe, for nothing
    here. pyrender is pinned (0.1.45); its ``_read_main_framebuffer`` is replaced on this one
    instance, and left alone if the internals it needs are not there."""
    inner = getattr(offscreen, "_renderer", None)
    if inner is None or not all(hasattr(inner, a) for a in ("_main_fb_ms", "_main_fb", "_main_fb_dims",
                                                            "_read_main_framebuffer")):  # fmt: skip
        return False
    from OpenGL import GL

    def read(scene, flags):
        width, height = inner._main_fb_dims[0], inner._main_fb_dims[1]
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb_ms)  # resolve the multisampled image
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, inner._main_fb)
        GL.glBlitFramebuffer(0, 0, width, height, 0, 0, width, height, GL.GL_COLOR_BUFFER_BIT, GL.GL_LINEAR)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, inner._main_fb)
        buf = GL.glReadPixels(0, 0, width, height, GL.GL_RGB, GL.GL_UNSIGNED_BYTE)
        img = np.frombuffer(buf, dtype=np.uint8).reshape(height, width, 3)
        return np.ascontiguousarray(img[::-1]), None  # GL's rows run bottom-up

    inner._read_main_framebuffer = read
    return True


def _direct_draw(offscreen):
    """A draw call that skips ``OffscreenRenderer.render``'s two ``eglMakeCurrent`` per frame (about
    0.15 ms each here) when this context is already current, as it is frame after frame; ``None``
    (use the public call) if pyrender's internals are not the ones it knows (pyrender is pinned)."""
    import ctypes

    plat, inner = getattr(offscreen, "_platform", None), getattr(offscreen, "_renderer", None)
    if inner is None or not hasattr(plat, "_egl_context") or not hasattr(plat, "make_current"):
        return None
    try:
        from OpenGL import EGL
    except ImportError:  # pragma: no cover - EGL is what made this context
        return None
    mine = ctypes.cast(plat._egl_context, ctypes.c_void_p).value
    inner.viewport_width, inner.viewport_height = offscreen.viewport_width, offscreen.viewport_height

    def draw(scene, flags):
        if ctypes.cast(EGL.eglGetCurrentContext(), ctypes.c_void_p).value != mine:
            plat.make_current()  # another renderer drew in between
        return inner.render(scene, flags)

    return draw


def _edge_distance(scene: Scene3D, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Distance from each point of the grid ``xs`` x ``ys`` (rows follow ``ys``) to the nearest
    floor-plan edge."""
    v = np.asarray(scene.layout.floor_plan.vertices, np.float32)
    X, Y = xs[None, :], ys[:, None]
    best = np.full((len(ys), len(xs)), np.inf, np.float32)
    for i in range(len(v)):
        a, b = v[i], v[(i + 1) % len(v)]
        ab = b - a
        t = np.clip(((X - a[0]) * ab[0] + (Y - a[1]) * ab[1]) * (1 / float(ab @ ab)), 0.0, 1.0)
        np.minimum(best, np.hypot(X - (a[0] + t * ab[0]), Y - (a[1] + t * ab[1])), out=best)
    return best


def _hash(a: np.ndarray) -> np.ndarray:
    v = np.sin(a * 12.9898) * 43758.5453
    return v - np.floor(v)


def _boards(xs: np.ndarray, ys: np.ndarray, width: float = 0.16, length: float = 1.3) -> np.ndarray:
    """Wooden floor boards along y with staggered joints over the grid ``xs`` x ``ys``, sRGB
    ``(len(ys), len(xs), 3)``."""
    col = np.floor(xs / width)  # (X,) the board each column of texels falls on
    stagger = _hash(col * 0.731 + 0.17)
    fx = xs / width - col
    pos = ys[:, None] / length + stagger[None, :]  # (Y, X) along the board, in board lengths
    row = np.floor(pos)
    tone = 0.93 + 0.12 * _hash(col[None, :] * 3.17 + row * 11.3)
    fy = pos - row
    gap = np.minimum((np.minimum(fx, 1 - fx) * width)[None, :], np.minimum(fy, 1 - fy) * length)
    tone *= 1.0 - 0.25 * np.exp(-gap / 0.006)
    base = np.asarray((0.74, 0.60, 0.45), np.float32)
    return np.clip(tone[..., None] * base, 0.0, 1.0)
