"""Procedural colored indoor scans: the app's built-in demo pair and training data for the learned model.

A scene is a box room (floor, four walls, optional ceiling) with furniture (cabinets, shelves with
books, tables, crates, cylinders), every part an Open3D triangle mesh in one
``open3d.t.geometry.RaycastingScene``. Each object carries a procedural texture that is evaluated
at the 3D hit point (vectorized numpy): tiles/checkerboards, wooden planks, wood rings, stripes,
smooth gradients, random color patches (Voronoi cells) and framed posters, times a fine "grain"
and a view-independent diffuse lighting term from a few point lights. Floors and walls are large
flat, geometrically featureless areas on which only color tells places apart.

A scan is what an RGB-D camera sees: a pinhole camera (OpenCV convention: x right, y down, z
forward) casts one ray per pixel; hits with ``min_depth < z < max_depth`` are kept, depth gets
Kinect-like Gaussian noise ``sigma(z) = depth_noise + depth_noise_quad * z**2``, colors get
Gaussian noise, the points are back-projected into the camera's own frame and voxel-downsampled
with :func:`gegs.geometry.neighbors.voxel_downsample`.

A pair is two scans of one scene. Camera 1 is placed looking into the room; camera 2 is camera 1
moved along a seeded path ``P2(s)`` (yaw about the vertical, sideways/forward translation, a
little pitch and roll, all proportional to ``s`` in [0, 1]). The overlap (3DMatch convention,
smaller side, :func:`gegs.geometry.neighbors.overlap_ratio`) falls with ``s``; a bracketed
false-position search on ``s`` measures it on the very clouds that are returned (the noise
streams are fixed per pixel, so a re-scan at the same ``s`` is bit-identical), which is how the
requested overlap is hit to about +-1 point. When a path cannot reach the request, a few re-seeded
paths are tried before a :class:`~gegs.errors.ConfigError` is raised. The target (second) scan
gets an exposure change: per-channel gain in about [0.8, 1.25] and a small offset, clipped to
[0, 1].

Determinism: everything derives from ``np.random.SeedSequence(seed)`` through spawned sub-streams
(no global RNG), the ray caster and voxel grid are deterministic, so the same seed and config give
bit-identical arrays.

Seeds ``>= EVAL_SEED_START`` (9000) are reserved for evaluation: generators of training data must
skip them (use :func:`training_seeds` or check :func:`is_eval_seed`).
"""

from __future__ import annotations

import colorsys
import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gegs.errors import ConfigError
from gegs.geometry.neighbors import OVERLAP_RADIUS, OVERLAP_VOXEL, overlap_bin, voxel_downsample
from gegs.geometry.se3 import invert, is_rigid, make_T
from gegs.types import Pair, PointCloud

# Seeds at or above this are reserved for evaluation; training-set generators must skip them.
EVAL_SEED_START = 9000

# Seed used by :func:`demo_pair` (a training-range seed; the demo is not an evaluation pair).
DEMO_SEED = 0
DEMO_OVERLAP = 0.5

# Search tolerances on the measured (min-side) overlap.
_TOL_GOAL = 0.008  # stop searching a path once this close
_TOL_ACCEPT = 0.02  # accept a path's best when this close (else try another path)
_TOL_LAST = 0.05  # after all paths, accept the overall best when this close, else ConfigError
_MAX_EVALS = 18  # overlap evaluations per path

_STREAMS = ("scene", "camera", "motion", "noise_src", "noise_tgt", "exposure")


def is_eval_seed(seed: int) -> bool:
    """True for seeds reserved for evaluation (``seed >= EVAL_SEED_START``)."""
    return int(seed) >= EVAL_SEED_START


def training_seeds(n: int, start: int = 0) -> list[int]:
    """``n`` consecutive training seeds from ``start``, never reaching the evaluation range.

    Raises:
        ConfigError: when ``start < 0`` or ``start + n`` would reach ``EVAL_SEED_START``.
    """
    if start < 0 or n < 0 or start + n > EVAL_SEED_START:
        raise ConfigError(
            f"training seeds [{start}, {start + n}) must lie in [0, {EVAL_SEED_START}): "
            f"seeds >= {EVAL_SEED_START} are reserved for evaluation"
        )
    return list(range(start, start + n))


def _streams(seed: int) -> dict[str, np.random.SeedSequence]:
    """Independent named sub-streams of one seed (spawned once, so each is fixed by the seed)."""
    root = np.random.SeedSequence(int(seed))
    return dict(zip(_STREAMS, root.spawn(len(_STREAMS)), strict=True))


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


@dataclass
class SynthConfig:
    """Everything that shapes a synthetic pair; every field has a default.

    Attributes:
        overlap: requested 3DMatch-convention overlap of the pair (min of the two sides), in
            [0.1, 0.9]. The result lands within about +-0.01 (guaranteed +-0.05, else ConfigError).
        seed: non-negative int; seeds >= 9000 are reserved for evaluation.
        width, height: image size in pixels, each in [16, 1280]. 320 x 240 with ``voxel=0.015``
            gives 20-70k points per scan (mostly 35-60k).
        fx_scale: focal length in units of ``width`` (``fx = fy = fx_scale * width``), in
            [0.4, 2.0]; 0.9 is ~58 deg horizontal field of view, like a Kinect.
        voxel: voxel size (m) of the returned clouds, in [0.002, 0.1] (1.5 cm: about a pixel's
            footprint at 4 m; smaller voxels barely add points at this resolution).
        min_depth, max_depth: kept depth range (m); 0.1 <= min_depth < max_depth <= 20.
        depth_noise: constant part ``a`` (m) of the depth noise ``sigma = a + b z^2``, in [0, 0.05].
        depth_noise_quad: quadratic part ``b`` (1/m), in [0, 0.02]. Both 0 disables depth noise.
        color_noise: per-pixel Gaussian color noise sigma (0-1 scale) before voxel averaging, in
            [0, 0.3]; 0 disables.
        exposure_change: strength of the target scan's exposure change in [0, 1] (bool accepted:
            True = 1, False = 0). At 1 the per-channel gains span about [0.8, 1.25] and the offsets
            [-0.03, 0.03]; 0 disables.
        lighting: strength in [0, 1] of the view-independent diffuse lighting (0 = flat textures).
        room_x, room_y: ranges (m) of the room's floor sides, within [2, 15].
        room_height: range (m) of the ceiling height, within [2, 6].
        ceiling: build a ceiling (else rays that go up see nothing).
        n_furniture: inclusive range of furniture pieces, within [0, 20].
        max_paths: re-seeded camera-2 paths tried before giving up, in [1, 20].
    """

    overlap: float = 0.5
    seed: int = 0
    width: int = 320
    height: int = 240
    fx_scale: float = 0.9
    voxel: float = 0.015
    min_depth: float = 0.1
    max_depth: float = 4.5
    depth_noise: float = 0.001
    depth_noise_quad: float = 0.0008
    color_noise: float = 0.02
    exposure_change: float | bool = 1.0
    lighting: float = 1.0
    room_x: tuple[float, float] = (3.5, 6.0)
    room_y: tuple[float, float] = (3.0, 5.0)
    room_height: tuple[float, float] = (2.4, 3.0)
    ceiling: bool = True
    n_furniture: tuple[int, int] = (3, 7)
    max_paths: int = 6

    def validate(self) -> SynthConfig:
        """Check every field; raises ConfigError naming the first bad one. Returns self."""

        def bad(name: str, expected: str) -> ConfigError:
            return ConfigError(f"SynthConfig.{name}: expected {expected}, got {getattr(self, name)!r}")

        def num(name: str, lo: float, hi: float) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise bad(name, f"a number in [{lo}, {hi}]")
            if not (math.isfinite(float(v)) and lo <= float(v) <= hi):
                raise bad(name, f"a number in [{lo}, {hi}]")

        def integer(name: str, lo: int, hi: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= int(v) <= hi:
                raise bad(name, f"an integer in [{lo}, {hi}]")

        def span(name: str, lo: float, hi: float) -> None:
            v = getattr(self, name)
            try:
                a, b = (float(x) for x in v)
            except (TypeError, ValueError):
                raise bad(name, f"a (low, high) pair within [{lo}, {hi}]") from None
            if not (lo <= a <= b <= hi):
                raise bad(name, f"a (low, high) pair with {lo} <= low <= high <= {hi}")

        num("overlap", 0.1, 0.9)
        integer("seed", 0, 2**63 - 1)
        integer("width", 16, 1280)
        integer("height", 16, 1280)
        num("fx_scale", 0.4, 2.0)
        num("voxel", 0.002, 0.1)
        num("min_depth", 0.1, 20.0)
        num("max_depth", 0.1, 20.0)
        if self.max_depth <= self.min_depth:
            raise bad("max_depth", f"more than min_depth={self.min_depth}")
        num("depth_noise", 0.0, 0.05)
        num("depth_noise_quad", 0.0, 0.02)
        num("color_noise", 0.0, 0.3)
        if not isinstance(self.exposure_change, bool):
            num("exposure_change", 0.0, 1.0)
        num("lighting", 0.0, 1.0)
        span("room_x", 2.0, 15.0)
        span("room_y", 2.0, 15.0)
        span("room_height", 2.0, 6.0)
        span("n_furniture", 0, 20)
        integer("max_paths", 1, 20)
        return self

    @property
    def exposure_strength(self) -> float:
        return float(self.exposure_change) if not isinstance(self.exposure_change, bool) else (
            1.0 if self.exposure_change else 0.0
        )


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics, OpenCV convention (pixel (u, v) = column, row; centres at integers)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_config(cls, config: SynthConfig, scale: float = 1.0) -> Intrinsics:
        """The config's camera, optionally at a reduced resolution ``scale`` (same field of view)."""
        w = max(4, int(round(config.width * scale)))
        h = max(4, int(round(config.height * scale)))
        f = config.fx_scale * w
        return cls(w, h, f, f, (w - 1) / 2.0, (h - 1) / 2.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def as_dict(self) -> dict[str, float]:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy}

    def ray_dirs(self) -> np.ndarray:
        """(H*W, 3) camera-frame ray directions with z = 1 (row-major over the image)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)
        return d.reshape(-1, 3)


# --------------------------------------------------------------------------------------------------
# Procedural noise and textures (vectorized numpy)
# --------------------------------------------------------------------------------------------------

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xC2B2AE3D27D4EB4F)
_M3 = np.uint64(0x165667B19E3779F9)
_F1 = np.uint64(0xBF58476D1CE4E5B9)
_F2 = np.uint64(0x94D049BB133111EB)


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic hash of integer lattice points to [0, 1) (splitmix64 finaliser)."""
    h = (
        ix.astype(np.int64).astype(np.uint64) * _M1
        ^ iy.astype(np.int64).astype(np.uint64) * _M2
        ^ iz.astype(np.int64).astype(np.uint64) * _M3
        ^ np.uint64(seed & 0xFFFFFFFFFFFFFFFF)
    )
    h ^= h >> np.uint64(30)
    h *= _F1
    h ^= h >> np.uint64(27)
    h *= _F2
    h ^= h >> np.uint64(31)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def value_noise(p: np.ndarray, freq: float, seed: int) -> np.ndarray:
    """Smooth 3D value noise in [0, 1] at points ``p`` (N, 3), lattice spacing ``1/freq`` metres."""
    q = np.asarray(p, dtype=np.float64) * freq
    i = np.floor(q)
    f = q - i
    f = f * f * (3.0 - 2.0 * f)
    i = i.astype(np.int64)
    out = np.zeros(len(q))
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1.0 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1.0 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1.0 - f[:, 2]
                out += wx * wy * wz * _hash01(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def fbm(p: np.ndarray, freq: float, seed: int, octaves: int = 3) -> np.ndarray:
    """Fractal sum of value noise octaves, normalised to about [0, 1]."""
    total = np.zeros(len(p))
    amp, norm = 1.0, 0.0
    for k in range(octaves):
        total += amp * value_noise(p, freq * (2.0**k), seed + 7919 * k)
        norm += amp
        amp *= 0.5
    return total / norm


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _mix(c0: np.ndarray, c1: np.ndarray, t: np.ndarray) -> np.ndarray:
    c0 = np.asarray(c0, dtype=np.float64)
    c1 = np.asarray(c1, dtype=np.float64)
    return c0 + (c1 - c0) * np.asarray(t)[:, None]


@dataclass
class Texture:
    """A procedural texture: ``kind`` and its parameters, plus overlays.

    Kinds and their params (colors are RGB in [0, 1], directions unit 3-vectors, lengths in m):

    - ``plain``: ``c0``.
    - ``gradient``: ``c0``, ``c1``, ``dir``, ``offset``, ``length``, ``warp`` (noise wobble).
    - ``stripes``: ``c0``, ``c1``, ``dir``, ``period``, ``duty``, ``warp``.
    - ``checker``: ``c0``, ``c1``, ``period``, ``offset`` (3,), ``grout`` (line width), ``grout_color``,
      ``grout_axes`` (world axes across the surface along which grout lines are drawn).
    - ``planks``: ``c0`` (wood), ``along``, ``across``, ``width``, ``length``, ``tint`` (per-plank
      variation), ``seed``.
    - ``wood``: ``c0`` (dark), ``c1`` (light), ``origin``, ``axis``, ``freq`` (rings/m), ``seed``.
    - ``patches``: ``centers`` (K, 3), ``colors`` (K, 3) - nearest-centre color cells.

    Overlays: ``grain`` (relative brightness noise amplitude) with ``grain_freq`` and ``seed``, and
    ``posters``: a list of dicts (``center``, ``u``, ``v``, ``normal``, ``half`` (2,), ``style``
    'grid' | 'rings' | 'bands', ``colors`` (k, 3), ``frame`` color, ``cells`` (gx, gy)).
    """

    kind: str
    params: dict[str, Any] = field(default_factory=dict)
    grain: float = 0.04
    grain_freq: float = 6.0
    seed: int = 0
    posters: list[dict[str, Any]] = field(default_factory=list)

    def evaluate(self, p: np.ndarray) -> np.ndarray:
        """Colors (N, 3) float64 of world points ``p`` (N, 3) on this object (not clipped)."""
        p = np.asarray(p, dtype=np.float64)
        c = _BASE[self.kind](self.params, p)
        if self.grain > 0:
            g = fbm(p, self.grain_freq, self.seed + 101, octaves=3)
            c = c * (1.0 + self.grain * 2.0 * (g - 0.5))[:, None]
        for poster in self.posters:
            c = _apply_poster(poster, p, c)
        return c


def _tex_plain(P: dict, p: np.ndarray) -> np.ndarray:
    return np.broadcast_to(np.asarray(P["c0"], dtype=np.float64), (len(p), 3)).copy()


def _tex_gradient(P: dict, p: np.ndarray) -> np.ndarray:
    t = (p @ P["dir"] - P["offset"]) / P["length"]
    if P.get("warp", 0.0):
        t = t + P["warp"] * (fbm(p, 0.7, P.get("seed", 0) + 3, octaves=2) - 0.5)
    return _mix(P["c0"], P["c1"], _smoothstep(0.0, 1.0, t))


def _tex_stripes(P: dict, p: np.ndarray) -> np.ndarray:
    phase = (p @ P["dir"]) / P["period"]
    if P.get("warp", 0.0):
        phase = phase + P["warp"] * fbm(p, 1.5, P.get("seed", 0) + 5, octaves=2)
    fr = phase - np.floor(phase)
    soft = 0.04
    m = _smoothstep(0.0, soft, fr) * (1.0 - _smoothstep(P["duty"], P["duty"] + soft, fr))
    return _mix(P["c0"], P["c1"], m)


def _tex_checker(P: dict, p: np.ndarray) -> np.ndarray:
    q = (p - P["offset"]) / P["period"]
    cell = np.floor(q)
    parity = (cell.sum(axis=1).astype(np.int64) % 2).astype(np.float64)
    c = _mix(P["c0"], P["c1"], parity)
    gw = P.get("grout", 0.0)
    if gw > 0:
        fr = q - cell
        # distance (in cell units) to the nearest cell edge along each axis; only axes that vary
        # across the surface produce lines, constant ones sit at a fixed fraction
        edge = np.minimum(fr, 1.0 - fr) * P["period"]
        line = np.zeros(len(p), dtype=bool)
        for k in P.get("grout_axes", (0, 1)):  # the axes that run across the surface
            line |= edge[:, k] < gw / 2
        c[line] = P["grout_color"]
    return c


def _tex_planks(P: dict, p: np.ndarray) -> np.ndarray:
    a = p @ P["along"]
    b = p @ P["across"]
    row = np.floor(b / P["width"])
    stagger = _hash01(row, row * 0 + 1, row * 0 + 2, P["seed"]) * P["length"]
    col = np.floor((a + stagger) / P["length"])
    h = _hash01(row, col, row * 0 + 3, P["seed"])
    tint = 1.0 + P["tint"] * (2.0 * h - 1.0)
    # grain: noise stretched along the plank direction
    pa = np.stack([a * 0.15, b * 4.0, h * 37.0], axis=1)
    grain = fbm(pa, 3.0, P["seed"] + 11, octaves=3)
    shade = tint * (0.82 + 0.3 * grain)
    # dark seams between planks
    fb = b / P["width"] - row
    fa = (a + stagger) / P["length"] - col
    seam = (np.minimum(fb, 1 - fb) * P["width"] < 0.003) | (np.minimum(fa, 1 - fa) * P["length"] < 0.003)
    shade = np.where(seam, 0.45, shade)
    return np.asarray(P["c0"], dtype=np.float64) * shade[:, None]


def _tex_wood(P: dict, p: np.ndarray) -> np.ndarray:
    d = p - P["origin"]
    along = d @ P["axis"]
    r = np.linalg.norm(d - along[:, None] * P["axis"], axis=1)
    turb = fbm(p, 4.0, P["seed"] + 13, octaves=3)
    v = 0.5 + 0.5 * np.sin(2 * np.pi * (r * P["freq"] + 1.2 * turb))
    return _mix(P["c0"], P["c1"], v**0.6)


def _tex_patches(P: dict, p: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    _, idx = cKDTree(P["centers"]).query(p, k=1)
    return np.asarray(P["colors"], dtype=np.float64)[idx]


_BASE = {
    "plain": _tex_plain,
    "gradient": _tex_gradient,
    "stripes": _tex_stripes,
    "checker": _tex_checker,
    "planks": _tex_planks,
    "wood": _tex_wood,
    "patches": _tex_patches,
}


def _apply_poster(P: dict, p: np.ndarray, c: np.ndarray) -> np.ndarray:
    d = p - P["center"]
    pu, pv, pn = d @ P["u"], d @ P["v"], d @ P["normal"]
    hu, hv = P["half"]
    inside = (np.abs(pu) <= hu) & (np.abs(pv) <= hv) & (np.abs(pn) < 0.03)
    if not inside.any():
        return c
    c = c.copy()
    x = (pu[inside] / hu + 1) / 2  # [0, 1] across the poster
    y = (pv[inside] / hv + 1) / 2
    cols = np.asarray(P["colors"], dtype=np.float64)
    if P["style"] == "grid":
        gx, gy = P["cells"]
        k = (np.minimum((x * gx).astype(int), gx - 1) + gx * np.minimum((y * gy).astype(int), gy - 1)) % len(cols)
        col = cols[k] * (0.85 + 0.3 * x)[:, None]
    elif P["style"] == "rings":
        r = np.hypot(x - P["cx"], y - P["cy"]) * P["freq"]
        k = np.floor(r).astype(int) % len(cols)
        col = cols[k]
    else:  # bands
        t = (x * P["dx"] + y * P["dy"]) * P["freq"]
        k = np.floor(t).astype(int) % len(cols)
        col = cols[k] * (0.8 + 0.4 * y)[:, None]
    frame = P["frame_width"]
    on_frame = (np.abs(pu[inside]) > hu - frame) | (np.abs(pv[inside]) > hv - frame)
    col[on_frame] = P["frame"]
    c[inside] = col
    return c


# --------------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------------


@dataclass
class SceneObject:
    """One textured object: its legacy Open3D meshes (world frame) and its texture."""

    name: str
    kind: str
    meshes: list[Any]
    texture: Texture
    footprint: tuple[float, float, float, float] | None = None  # (x0, y0, x1, y1) for furniture
    top: float = 0.0  # height of its top (m)


@dataclass
class Scene:
    """A procedural room: ``size`` (Lx, Ly, H) with the floor at z = 0 and the room in
    [0, Lx] x [0, Ly] x [0, H]; ``objects`` (room surfaces then furniture); point ``lights`` (L, 3)
    with ``light_power`` (L,). The ray caster is built on first use."""

    size: tuple[float, float, float]
    objects: list[SceneObject]
    lights: np.ndarray
    light_power: np.ndarray
    seed_info: str = ""
    _raycaster: Any = field(default=None, repr=False)
    _geom_to_obj: np.ndarray | None = field(default=None, repr=False)

    @property
    def raycaster(self) -> Any:
        if self._raycaster is None:
            import open3d as o3d

            rc = o3d.t.geometry.RaycastingScene()
            g2o = []
            for oi, obj in enumerate(self.objects):
                for m in obj.meshes:
                    gid = rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
                    if gid != len(g2o):
                        raise RuntimeError("unexpected geometry id order from RaycastingScene")
                    g2o.append(oi)
            self._raycaster = rc
            self._geom_to_obj = np.asarray(g2o, dtype=np.int64)
        return self._raycaster

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        """Cast rays; returns ``t`` (N,) hit parameter in units of the direction length (inf on a
        miss), ``obj`` (N,) object index (-1 on a miss) and ``normal`` (N, 3)."""
        import open3d as o3d

        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        out = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        t = out["t_hit"].numpy().astype(np.float64)
        gid = out["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        obj = np.full(len(t), -1, dtype=np.int64)
        obj[hit] = self._geom_to_obj[gid[hit]]
        return {"t": t, "obj": obj, "normal": out["primitive_normals"].numpy().astype(np.float64)}

    def shade(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        """View-independent diffuse lighting factor (N,) at points ``p`` with normals ``n``."""
        s = np.full(len(p), 0.55)
        for lp, power in zip(self.lights, self.light_power, strict=True):
            d = lp - p
            dist = np.linalg.norm(d, axis=1) + 1e-9
            cos = np.abs(np.einsum("ij,ij->i", n, d)) / dist
            s += power * cos / (1.0 + (dist / 2.5) ** 2)
        return s

    def free(self, xy: np.ndarray, margin: float = 0.3, z: float | None = None) -> bool:
        """Whether a camera at ``xy`` (and height ``z``) is inside the room, ``margin`` from walls,
        and outside every furniture footprint grown by ``margin`` (unless above its top)."""
        Lx, Ly, _ = self.size
        x, y = float(xy[0]), float(xy[1])
        if not (margin <= x <= Lx - margin and margin <= y <= Ly - margin):
            return False
        for obj in self.objects:
            if obj.footprint is None:
                continue
            if z is not None and z > obj.top + 0.5:
                continue
            x0, y0, x1, y1 = obj.footprint
            if x0 - margin <= x <= x1 + margin and y0 - margin <= y <= y1 + margin:
                return False
        return True


def _box(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float) -> Any:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
    m.translate((x0, y0, z0))
    return m


def _cylinder(x: float, y: float, z0: float, r: float, h: float) -> Any:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=h, resolution=32, split=1)
    m.translate((x, y, z0 + h / 2))
    return m


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.asarray(colorsys.hsv_to_rgb(h % 1.0, s, v))


def _rand_color(rng: np.random.Generator, s: tuple[float, float] = (0.2, 0.8),
                v: tuple[float, float] = (0.35, 0.95)) -> np.ndarray:
    return _hsv(rng.uniform(), rng.uniform(*s), rng.uniform(*v))


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _in_plane_dir(rng: np.random.Generator, normal: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(normal, a))
    w = np.cross(normal, u)
    th = rng.uniform(0, np.pi)
    return _unit(np.cos(th) * u + np.sin(th) * w)


def _seed_of(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31 - 1))


def _floor_texture(rng: np.random.Generator, Lx: float, Ly: float) -> Texture:
    kind = rng.choice(["checker", "planks", "patches", "wood_tiles"])
    seed = _seed_of(rng)
    if kind == "checker":
        c0 = _rand_color(rng, (0.0, 0.4), (0.6, 0.95))
        c1 = _rand_color(rng, (0.1, 0.7), (0.15, 0.55))
        period = rng.uniform(0.3, 0.6)
        P = {"c0": c0, "c1": c1, "period": period, "offset": rng.uniform(0, period, 3),
             "grout": rng.uniform(0.004, 0.01), "grout_color": _rand_color(rng, (0, 0.2), (0.3, 0.6)),
             "grout_axes": (0, 1)}
        return Texture("checker", P, grain=0.06, grain_freq=5.0, seed=seed)
    if kind == "planks":
        along = np.array([1.0, 0.0, 0.0]) if rng.uniform() < 0.5 else np.array([0.0, 1.0, 0.0])
        across = np.array([along[1], along[0], 0.0])
        P = {"c0": _hsv(rng.uniform(0.04, 0.11), rng.uniform(0.45, 0.75), rng.uniform(0.45, 0.8)),
             "along": along, "across": across, "width": rng.uniform(0.1, 0.22),
             "length": rng.uniform(0.9, 1.8), "tint": rng.uniform(0.12, 0.28), "seed": seed}
        return Texture("planks", P, grain=0.0, seed=seed)
    if kind == "patches":
        k = int(rng.integers(25, 60))
        centers = np.column_stack([rng.uniform(0, Lx, k), rng.uniform(0, Ly, k), np.zeros(k)])
        base_h = rng.uniform()
        colors = np.array([_hsv(base_h + rng.normal(0, 0.12), rng.uniform(0.2, 0.7), rng.uniform(0.3, 0.9))
                           for _ in range(k)])
        return Texture("patches", {"centers": centers, "colors": colors}, grain=0.08, seed=seed)
    # large checker of two wood tones with wood grain via stripes of warped noise
    P = {"c0": _hsv(rng.uniform(0.05, 0.1), 0.6, rng.uniform(0.35, 0.55)),
         "c1": _hsv(rng.uniform(0.06, 0.12), 0.45, rng.uniform(0.6, 0.85)),
         "period": rng.uniform(0.4, 0.8), "offset": rng.uniform(0, 1, 3), "grout": 0.0}
    return Texture("checker", P, grain=0.15, grain_freq=9.0, seed=seed)


def _wall_texture(rng: np.random.Generator, normal: np.ndarray, feature: bool, H: float) -> Texture:
    seed = _seed_of(rng)
    paint = _rand_color(rng, (0.05, 0.35), (0.65, 0.95))
    if feature:
        kind = rng.choice(["stripes", "patches", "gradient"])
    else:
        kind = rng.choice(["plain", "gradient"])
    if kind == "plain":  # painted, with blotchy large-scale unevenness
        tex = Texture("plain", {"c0": paint}, grain=0.12, grain_freq=1.2, seed=seed)
    elif kind == "gradient":
        dirn = _in_plane_dir(rng, normal)
        P = {"c0": paint, "c1": _rand_color(rng, (0.1, 0.6), (0.4, 0.9)), "dir": dirn,
             "offset": rng.uniform(-1, 1), "length": rng.uniform(1.5, 4.0), "warp": 0.3, "seed": seed}
        tex = Texture("gradient", P, grain=0.05, seed=seed)
    elif kind == "stripes":
        vertical = rng.uniform() < 0.6
        dirn = _unit(np.cross(normal, [0, 0, 1])) if vertical else np.array([0.0, 0.0, 1.0])
        P = {"c0": paint, "c1": _rand_color(rng, (0.2, 0.7), (0.3, 0.85)), "dir": dirn,
             "period": rng.uniform(0.12, 0.5), "duty": rng.uniform(0.3, 0.6), "warp": 0.0, "seed": seed}
        tex = Texture("stripes", P, grain=0.04, seed=seed)
    else:
        tex = Texture("patches", {}, grain=0.05, seed=seed)  # filled in by the caller (needs extent)
    return tex


def _posters(rng: np.random.Generator, center_line: np.ndarray, normal: np.ndarray, along: np.ndarray,
             wall_len: float, H: float, n: int) -> list[dict[str, Any]]:
    out = []
    for _ in range(n):
        hu, hv = rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.5)
        s = rng.uniform(hu + 0.1, max(hu + 0.11, wall_len - hu - 0.1))
        z = rng.uniform(max(0.9, hv + 0.3), max(0.91, H - hv - 0.2))
        style = str(rng.choice(["grid", "rings", "bands"]))
        k = int(rng.integers(3, 7))
        P = {"center": center_line + along * s + np.array([0, 0, z]), "u": along,
             "v": np.array([0.0, 0.0, 1.0]), "normal": normal, "half": (hu, hv), "style": style,
             "colors": np.array([_rand_color(rng, (0.3, 1.0), (0.2, 1.0)) for _ in range(k)]),
             "frame": _rand_color(rng, (0.0, 0.3), (0.05, 0.9)), "frame_width": rng.uniform(0.01, 0.04),
             "cells": (int(rng.integers(2, 5)), int(rng.integers(2, 5))), "cx": rng.uniform(0.2, 0.8),
             "cy": rng.uniform(0.2, 0.8), "freq": rng.uniform(3.0, 8.0),
             "dx": rng.uniform(-1, 1), "dy": rng.uniform(-1, 1)}
        out.append(P)
    return out


def _furniture_texture(rng: np.random.Generator, origin: np.ndarray, axis: np.ndarray) -> Texture:
    seed = _seed_of(rng)
    kind = rng.choice(["wood", "wood", "plain", "stripes", "checker"])
    if kind == "wood":
        P = {"c0": _hsv(rng.uniform(0.04, 0.1), rng.uniform(0.5, 0.8), rng.uniform(0.25, 0.45)),
             "c1": _hsv(rng.uniform(0.06, 0.12), rng.uniform(0.35, 0.6), rng.uniform(0.55, 0.85)),
             "origin": origin + rng.normal(0, 0.3, 3), "axis": axis, "freq": rng.uniform(8, 20), "seed": seed}
        return Texture("wood", P, grain=0.03, seed=seed)
    if kind == "plain":
        return Texture("plain", {"c0": _rand_color(rng)}, grain=0.06, seed=seed)
    if kind == "stripes":
        P = {"c0": _rand_color(rng), "c1": _rand_color(rng), "dir": _unit(rng.normal(size=3)),
             "period": rng.uniform(0.05, 0.2), "duty": 0.5, "warp": 0.2, "seed": seed}
        return Texture("stripes", P, grain=0.04, seed=seed)
    P = {"c0": _rand_color(rng), "c1": _rand_color(rng), "period": rng.uniform(0.05, 0.15),
         "offset": rng.uniform(0, 1, 3), "grout": 0.0}
    return Texture("checker", P, grain=0.04, seed=seed)


def make_scene(seed: int | np.random.Generator = 0, config: SynthConfig | None = None) -> Scene:
    """Build a procedural room deterministically from ``seed`` (an int: the same scene that
    :func:`make_pair` builds for that seed) or from a numpy Generator.

    Args:
        seed: int >= 0 or ``np.random.Generator``.
        config: room size / furniture / ceiling ranges (defaults: ``SynthConfig()``).
    """
    config = config.validate() if config is not None else SynthConfig()
    if isinstance(seed, np.random.Generator):
        rng = seed
        info = "generator"
    else:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"make_scene: seed must be an int >= 0 or a numpy Generator, got {seed!r}")
        rng = np.random.default_rng(_streams(int(seed))["scene"])
        info = f"seed {int(seed)}"

    Lx = float(rng.uniform(*config.room_x))
    Ly = float(rng.uniform(*config.room_y))
    H = float(rng.uniform(*config.room_height))
    th = 0.1
    objects: list[SceneObject] = []
    objects.append(SceneObject("floor", "floor", [_box(-th, -th, -th, Lx + th, Ly + th, 0.0)],
                               _floor_texture(rng, Lx, Ly)))
    if config.ceiling:
        ct = Texture("plain", {"c0": _rand_color(rng, (0.0, 0.1), (0.85, 0.97))}, grain=0.03,
                     seed=_seed_of(rng))
        objects.append(SceneObject("ceiling", "ceiling", [_box(-th, -th, H, Lx + th, Ly + th, H + th)], ct))

    # walls: (name, mesh, inward normal, a point at floor level at the wall's start, along, length)
    walls = [
        ("wall_x0", _box(-th, -th, -th, 0.0, Ly + th, H + th), np.array([1.0, 0, 0]),
         np.array([0.0, 0, 0]), np.array([0, 1.0, 0]), Ly),
        ("wall_x1", _box(Lx, -th, -th, Lx + th, Ly + th, H + th), np.array([-1.0, 0, 0]),
         np.array([Lx, 0, 0]), np.array([0, 1.0, 0]), Ly),
        ("wall_y0", _box(-th, -th, -th, Lx + th, 0.0, H + th), np.array([0, 1.0, 0]),
         np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), Lx),
        ("wall_y1", _box(-th, Ly, -th, Lx + th, Ly + th, H + th), np.array([0, -1.0, 0]),
         np.array([0.0, Ly, 0]), np.array([1.0, 0, 0]), Lx),
    ]
    n_feature = int(rng.integers(2, 4))
    feature_walls = set(rng.permutation(4)[:n_feature].tolist())
    for wi, (name, mesh, normal, start, along, length) in enumerate(walls):
        tex = _wall_texture(rng, normal, wi in feature_walls, H)
        if tex.kind == "patches":
            k = int(rng.integers(12, 30))
            s = rng.uniform(0, length, k)
            z = rng.uniform(0, H, k)
            centers = start[None, :] + s[:, None] * along[None, :] + z[:, None] * np.array([0, 0, 1.0])
            tex.params = {"centers": centers,
                          "colors": np.array([_rand_color(rng, (0.1, 0.7), (0.4, 0.95)) for _ in range(k)])}
        n_post = int(rng.integers(1, 4))
        tex.posters = _posters(rng, start, normal, along, length, H, n_post)
        objects.append(SceneObject(name, "wall", [mesh], tex))

    # furniture, axis-aligned, non-overlapping footprints
    lo, hi = config.n_furniture
    n_furn = int(rng.integers(int(lo), int(hi) + 1))
    rects: list[tuple[float, float, float, float]] = []

    def fits(r: tuple[float, float, float, float]) -> bool:
        x0, y0, x1, y1 = r
        if x0 < 0 or y0 < 0 or x1 > Lx or y1 > Ly:
            return False
        return all(x1 + 0.1 <= a0 or a1 + 0.1 <= x0 or y1 + 0.1 <= b0 or b1 + 0.1 <= y0
                   for a0, b0, a1, b1 in rects)

    def against_wall(w: float, d: float) -> tuple[float, float, float, float, np.ndarray]:
        side = int(rng.integers(0, 4))
        if side == 0:
            y = rng.uniform(0, Ly - w)
            return 0.0, y, d, y + w, np.array([0, 1.0, 0])
        if side == 1:
            y = rng.uniform(0, Ly - w)
            return Lx - d, y, Lx, y + w, np.array([0, 1.0, 0])
        if side == 2:
            x = rng.uniform(0, Lx - w)
            return x, 0.0, x + w, d, np.array([1.0, 0, 0])
        x = rng.uniform(0, Lx - w)
        return x, Ly - d, x + w, Ly, np.array([1.0, 0, 0])

    for fi in range(n_furn):
        kind = str(rng.choice(["cabinet", "shelf", "table", "crate", "cylinder"], p=[0.25, 0.2, 0.25, 0.15, 0.15]))
        for _try in range(40):
            if kind in ("cabinet", "shelf"):
                w = rng.uniform(0.5, 1.3)
                d = rng.uniform(0.35, 0.6) if kind == "cabinet" else rng.uniform(0.28, 0.4)
                x0, y0, x1, y1, along = against_wall(w, d)
            elif kind == "table":
                w, d = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0)
                if rng.uniform() < 0.5:
                    w, d = d, w
                x0, y0 = rng.uniform(0.3, Lx - w - 0.3), rng.uniform(0.3, Ly - d - 0.3)
                x1, y1 = x0 + w, y0 + d
                along = np.array([1.0, 0, 0]) if w > d else np.array([0, 1.0, 0])
            elif kind == "crate":
                w, d = rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.7)
                x0, y0 = rng.uniform(0.1, Lx - w - 0.1), rng.uniform(0.1, Ly - d - 0.1)
                x1, y1 = x0 + w, y0 + d
                along = np.array([1.0, 0, 0])
            else:
                r = rng.uniform(0.1, 0.3)
                cx, cy = rng.uniform(r + 0.1, Lx - r - 0.1), rng.uniform(r + 0.1, Ly - r - 0.1)
                x0, y0, x1, y1 = cx - r, cy - r, cx + r, cy + r
                along = np.array([0, 0, 1.0])
            if fits((x0, y0, x1, y1)):
                break
        else:
            continue
        rects.append((x0, y0, x1, y1))
        center = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
        tex = _furniture_texture(rng, center, along)
        meshes = []
        if kind == "cabinet":
            h = rng.uniform(0.6, 2.0)
            meshes.append(_box(x0, y0, 0.0, x1, y1, h))
            top = h
        elif kind == "shelf":
            h = rng.uniform(1.2, 2.1)
            t = 0.025
            open_axis = 0 if (x1 - x0) < (y1 - y0) else 1  # the short side faces the room
            if open_axis == 0:  # along y, sides at y0/y1
                meshes += [_box(x0, y0, 0, x1, y0 + t, h), _box(x0, y1 - t, 0, x1, y1, h)]
                back = (x0, y0, 0, x0 + t, y1, h) if x0 < 0.05 else (x1 - t, y0, 0, x1, y1, h)
            else:
                meshes += [_box(x0, y0, 0, x0 + t, y1, h), _box(x1 - t, y0, 0, x1, y1, h)]
                back = (x0, y0, 0, x1, y0 + t, h) if y0 < 0.05 else (x0, y1 - t, 0, x1, y1, h)
            meshes.append(_box(*back))
            n_boards = int(rng.integers(3, 6))
            for b in range(n_boards + 1):
                z = b * (h - t) / n_boards
                meshes.append(_box(x0, y0, z, x1, y1, z + t))
            top = h
            # books on the boards: a separate object with color patches
            books = []
            book_colors = []
            for b in range(n_boards):
                z = b * (h - t) / n_boards + t
                gap = (h - t) / n_boards - t
                span_lo, span_hi = (y0 + t, y1 - t) if open_axis == 0 else (x0 + t, x1 - t)
                pos = span_lo + rng.uniform(0, 0.1)
                while pos < span_hi - 0.05:
                    bw = rng.uniform(0.02, 0.06)
                    bh = rng.uniform(0.5, 0.9) * gap
                    if pos + bw > span_hi:
                        break
                    if rng.uniform() < 0.8:
                        if open_axis == 0:
                            bx0, bx1 = (x0 + t, x1 - rng.uniform(0, 0.08)) if x0 < 0.05 else (
                                x0 + rng.uniform(0, 0.08), x1 - t)
                            books.append(_box(bx0, pos, z, bx1, pos + bw, z + bh))
                        else:
                            by0, by1 = (y0 + t, y1 - rng.uniform(0, 0.08)) if y0 < 0.05 else (
                                y0 + rng.uniform(0, 0.08), y1 - t)
                            books.append(_box(pos, by0, z, pos + bw, by1, z + bh))
                        c = np.array([(x0 + x1) / 2, (y0 + y1) / 2, z + bh / 2])
                        if open_axis == 0:
                            c[1] = pos + bw / 2
                        else:
                            c[0] = pos + bw / 2
                        book_colors.append((c, _rand_color(rng, (0.3, 0.9), (0.2, 0.9))))
                    pos += bw + rng.uniform(0.0, 0.02)
            if books:
                centers = np.array([c for c, _ in book_colors])
                colors = np.array([col for _, col in book_colors])
                btex = Texture("patches", {"centers": centers, "colors": colors}, grain=0.05,
                               seed=_seed_of(rng))
                objects.append(SceneObject(f"books_{fi}", "books", books, btex))
        elif kind == "table":
            h = rng.uniform(0.7, 0.78)
            t = 0.04
            leg = 0.05
            meshes.append(_box(x0, y0, h - t, x1, y1, h))
            for lx, ly in ((x0, y0), (x1 - leg, y0), (x0, y1 - leg), (x1 - leg, y1 - leg)):
                meshes.append(_box(lx, ly, 0.0, lx + leg, ly + leg, h - t))
            top = h
        elif kind == "crate":
            h = rng.uniform(0.3, 0.8)
            meshes.append(_box(x0, y0, 0.0, x1, y1, h))
            top = h
        else:
            r = (x1 - x0) / 2
            h = H if rng.uniform() < 0.25 else rng.uniform(0.3, 1.2)
            meshes.append(_cylinder((x0 + x1) / 2, (y0 + y1) / 2, 0.0, r, h))
            top = h
        objects.append(SceneObject(f"{kind}_{fi}", kind, meshes, tex, footprint=(x0, y0, x1, y1), top=top))

    n_lights = int(rng.integers(1, 4))
    lights = np.column_stack([rng.uniform(0.2 * Lx, 0.8 * Lx, n_lights), rng.uniform(0.2 * Ly, 0.8 * Ly, n_lights),
                              np.full(n_lights, H - 0.15)])
    power = rng.uniform(0.3, 0.7, n_lights)
    power *= 0.9 / power.sum()
    return Scene((Lx, Ly, H), objects, lights, power, seed_info=info)


# --------------------------------------------------------------------------------------------------
# Scanning
# --------------------------------------------------------------------------------------------------


def _as_intrinsics(intrinsics: Intrinsics | np.ndarray | dict, config: SynthConfig) -> Intrinsics:
    if isinstance(intrinsics, Intrinsics):
        return intrinsics
    if isinstance(intrinsics, dict):
        return Intrinsics(**intrinsics)
    K = np.asarray(intrinsics, dtype=np.float64)
    if K.shape != (3, 3):
        raise ConfigError(f"scan: intrinsics must be Intrinsics, a dict or a 3x3 K, got shape {K.shape}")
    return Intrinsics(config.width, config.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])


def scan(
    scene: Scene,
    cam_to_world: np.ndarray,
    intrinsics: Intrinsics | np.ndarray | dict,
    rng: np.random.Generator | np.random.SeedSequence | int | None,
    config: SynthConfig | None = None,
    *,
    with_color: bool = True,
    name: str = "synthetic scan",
) -> PointCloud:
    """One simulated RGB-D scan, as a voxel-downsampled colored cloud in the camera's own frame.

    Args:
        scene: from :func:`make_scene`.
        cam_to_world: 4x4 camera pose (OpenCV camera: x right, y down, z forward).
        intrinsics: :class:`Intrinsics`, its dict, or a 3x3 K (size then from ``config``).
        rng: noise stream. Depth noise is drawn first as one value per pixel, then color noise as
            three per pixel, so the noise at a pixel does not depend on what the other pixels hit
            and a geometry-only scan (``with_color=False``) has the same points as a full one.
        config: noise levels, depth range and voxel (defaults: ``SynthConfig()``).
        with_color: evaluate textures (else ``rgb`` is None; positions are unchanged).
    Returns:
        PointCloud with float32 xyz (camera frame, metres) and rgb in [0, 1].
    """
    config = config or SynthConfig()
    intr = _as_intrinsics(intrinsics, config)
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    P = np.asarray(cam_to_world, dtype=np.float64)
    if not is_rigid(P):
        raise ConfigError("scan: cam_to_world must be a 4x4 rigid transform")
    d_cam = intr.ray_dirs()
    d_world = d_cam @ P[:3, :3].T
    origins = np.broadcast_to(P[:3, 3], d_world.shape)
    hit = scene.cast(origins, d_world)
    z = hit["t"]  # ray directions have unit z, so the hit parameter is the depth
    n_pix = len(z)
    finite = np.isfinite(z)
    z_true = np.where(finite, z, 0.0)
    if config.depth_noise > 0 or config.depth_noise_quad > 0:
        sigma = config.depth_noise + config.depth_noise_quad * z_true**2
        z_meas = z_true + sigma * rng.standard_normal(n_pix)
    else:
        z_meas = z_true
    keep = finite & (z_meas > config.min_depth) & (z_meas < config.max_depth)
    xyz = d_cam[keep] * z_meas[keep, None]
    rgb = None
    if with_color:
        cnoise = rng.standard_normal((n_pix, 3)) if config.color_noise > 0 else None
        p_world = P[:3, 3] + d_world[keep] * z_true[keep, None]
        obj = hit["obj"][keep]
        normals = hit["normal"][keep]
        rgb = np.zeros((len(p_world), 3))
        for oi in np.unique(obj):
            m = obj == oi
            rgb[m] = scene.objects[int(oi)].texture.evaluate(p_world[m])
        if config.lighting > 0:
            s = scene.shade(p_world, normals)
            rgb *= (1.0 + config.lighting * (s - 1.0))[:, None]
        if cnoise is not None:
            rgb += config.color_noise * cnoise[keep]
        rgb = np.clip(rgb, 0.0, 1.0)
    if len(xyz) == 0:
        return PointCloud(np.zeros((0, 3), np.float32), None if rgb is None else np.zeros((0, 3), np.float32), name)
    xyz_d, rgb_d = voxel_downsample(xyz, rgb, config.voxel)
    if rgb_d is not None:
        rgb_d = np.clip(rgb_d, 0.0, 1.0)
    return PointCloud(xyz_d, rgb_d, name)


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world pose (OpenCV camera) at ``eye`` looking at ``target`` with world z up,
    rolled by ``roll`` radians about the optical axis."""
    eye = np.asarray(eye, dtype=np.float64)
    f = _unit(np.asarray(target, dtype=np.float64) - eye)
    r = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(r) < 1e-6:
        r = np.array([1.0, 0.0, 0.0])
    r = _unit(r)
    d = np.cross(f, r)
    R = np.column_stack([r, d, f])
    return make_T(R @ _rot_z(roll), eye)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _view_score(scene: Scene, pose: np.ndarray, config: SynthConfig) -> float:
    """How good a view is (higher better; < 0 unusable), from a cheap 40x30 depth probe."""
    intr = Intrinsics(40, 30, config.fx_scale * 40, config.fx_scale * 40, 19.5, 14.5)
    d_cam = intr.ray_dirs()
    d_world = d_cam @ pose[:3, :3].T
    z = scene.cast(np.broadcast_to(pose[:3, 3], d_world.shape), d_world)["t"]
    valid = np.isfinite(z) & (z > config.min_depth) & (z < config.max_depth)
    frac = valid.mean()
    if frac < 0.6:
        return -1.0
    zv = z[valid]
    near = np.mean(zv < 0.6)
    med = float(np.median(zv))
    return float(frac - 2.0 * near + 0.3 * min(med, 3.0) - (0.0 if med > 1.2 else 1.0))


def _place_camera1(scene: Scene, rng: np.random.Generator, config: SynthConfig) -> np.ndarray:
    Lx, Ly, H = scene.size
    best, best_score = None, -np.inf
    for _ in range(40):
        eye = np.array([rng.uniform(0.5, Lx - 0.5), rng.uniform(0.5, Ly - 0.5),
                        rng.uniform(1.2, min(1.8, H - 0.4))])
        if not scene.free(eye[:2], 0.35, eye[2]):
            continue
        for _t in range(4):
            tgt = np.array([rng.uniform(0.3, Lx - 0.3), rng.uniform(0.3, Ly - 0.3), rng.uniform(0.2, 1.2)])
            if np.hypot(*(tgt - eye)[:2]) < 1.5:
                continue
            pose = look_at(eye, tgt, roll=rng.uniform(-0.05, 0.05))
            sc = _view_score(scene, pose, config)
            if sc > best_score:
                best, best_score = pose, sc
            if sc > 1.2:
                return pose
    if best is None:  # a degenerate room: stand in the middle looking along x
        eye = np.array([Lx / 2, Ly / 2, min(1.5, H - 0.4)])
        best = look_at(eye, eye + np.array([1.0, 0.0, -0.4]))
    return best


@dataclass
class _Path:
    """Camera 2 as a function of s in [0, 1]: P2(s) = translate(c1 + s t) * Rz(s yaw) R1 Rx(s pitch) Rz(s roll)."""

    P1: np.ndarray
    yaw: float
    pitch: float
    roll: float
    t: np.ndarray

    def pose(self, s: float) -> np.ndarray:
        R = _rot_z(s * self.yaw) @ self.P1[:3, :3] @ _rot_x(s * self.pitch) @ _rot_z(s * self.roll)
        return make_T(R, self.P1[:3, 3] + s * self.t)

    def as_dict(self) -> dict[str, Any]:
        return {"yaw_deg": math.degrees(self.yaw), "pitch_deg": math.degrees(self.pitch),
                "roll_deg": math.degrees(self.roll), "translation": self.t.tolist()}


def _make_path(scene: Scene, P1: np.ndarray, rng: np.random.Generator, config: SynthConfig) -> _Path:
    """A seeded camera-2 path from camera 1: a yaw of 75-110 deg (either way) with a sideways
    translation of up to 1.2 m (with the turn or against it, as in an orbit), a little pitch and
    roll. The path stays in free space and, where possible, keeps looking into the room (no
    close-up of a wall) along its length."""
    fwd = P1[:3, 2].copy()
    fwd[2] = 0.0
    fwd = _unit(fwd) if np.linalg.norm(fwd) > 1e-6 else np.array([1.0, 0.0, 0.0])
    right = np.cross(fwd, [0.0, 0.0, 1.0])  # camera x projected on the floor
    c1 = P1[:3, 3]
    _, _, H = scene.size
    best, best_score = None, -np.inf
    for _ in range(12):
        sign = 1.0 if rng.uniform() < 0.5 else -1.0
        yaw = sign * math.radians(rng.uniform(75.0, 110.0))
        pitch = math.radians(rng.uniform(-12.0, 12.0))
        roll = math.radians(rng.uniform(-4.0, 4.0))
        # yaw > 0 turns the camera to the left (towards -x_cam); move with it or against it (orbit)
        side = -sign if rng.uniform() < 0.6 else sign
        phi = math.radians(rng.uniform(-60.0, 60.0))
        dirn = math.cos(phi) * side * right + math.sin(phi) * fwd
        length = rng.uniform(0.4, 1.2)
        dz = rng.uniform(-0.15, 0.15)
        t = np.zeros(3)  # pure rotation is always in free space
        for _shrink in range(3):
            cand = dirn * length + np.array([0.0, 0.0, dz])
            pts = c1[None, :] + np.linspace(0, 1, 11)[:, None] * cand[None, :]
            if all(scene.free(q[:2], 0.3, q[2]) and 0.5 < q[2] < H - 0.25 for q in pts):
                t = cand
                break
            length *= 0.6
        path = _Path(P1, yaw, pitch, roll, t)
        score = min(_view_score(scene, path.pose(s), config) for s in (0.25, 0.5, 0.75, 1.0))
        if score > best_score:
            best, best_score = path, score
        if score >= 0.8:
            break
    return best


# --------------------------------------------------------------------------------------------------
# Pairs
# --------------------------------------------------------------------------------------------------


class _OverlapRef:
    """:func:`gegs.geometry.neighbors.overlap_ratio` against a fixed source, result for result
    identical (same voxelization, transform and radius test) but faster: the source voxelization
    is done once and KD-tree queries stop at the radius (an unbounded nearest-neighbour query from
    far-away points is what makes the plain version slow)."""

    def __init__(self, src_xyz: np.ndarray) -> None:
        self.src = np.asarray(voxel_downsample(src_xyz, None, OVERLAP_VOXEL)[0], dtype=np.float64)

    def ratio(self, tgt_xyz: np.ndarray, T: np.ndarray) -> tuple[float, float]:
        from scipy.spatial import cKDTree

        if len(self.src) == 0 or len(tgt_xyz) == 0:
            return 0.0, 0.0
        T = np.asarray(T, dtype=np.float64)
        tgt = np.asarray(voxel_downsample(tgt_xyz, None, OVERLAP_VOXEL)[0], dtype=np.float64)
        src_in_tgt = self.src @ T[:3, :3].T + T[:3, 3]
        bound = OVERLAP_RADIUS * 1.01 + 1e-6

        def frac(a: np.ndarray, b: np.ndarray) -> float:
            d, _ = cKDTree(b).query(a, k=1, workers=-1, distance_upper_bound=bound)
            return float(np.mean(d <= OVERLAP_RADIUS))

        return frac(src_in_tgt, tgt), frac(tgt, src_in_tgt)


def _exposure(rng: np.random.Generator, strength: float) -> tuple[np.ndarray, np.ndarray]:
    lg = math.log(1.25)
    common = rng.uniform(-0.6, 0.6) * lg
    chan = rng.uniform(-0.4, 0.4, 3) * lg
    offset = rng.uniform(-0.03, 0.03, 3)
    return np.exp(strength * (common + chan)), strength * offset


def make_pair(config: SynthConfig | None = None, **overrides: Any) -> Pair:
    """A synthetic pair of scans of one procedural room with the requested overlap.

    Args:
        config: a :class:`SynthConfig` (defaults when None); ``overrides`` replace its fields,
            e.g. ``make_pair(overlap=0.3, seed=4)``.
    Returns:
        Pair with ``src`` (camera 1), ``tgt`` (camera 2, with the exposure change), each in its own
        camera frame, ``T_gt = inv(P_tgt) @ P_src`` (src into tgt), name
        ``synth_ov{int(overlap*100)}_s{seed}`` and meta (dataset, seed, requested/measured overlap,
        overlap_bin, intrinsics, voxel_size, gt_kind, has_rgb, camera poses, exposure, search info).
    Raises:
        ConfigError: an unknown or out-of-range field, or an overlap this seed's camera paths
            cannot reach within 0.05.
    """
    config = config if config is not None else SynthConfig()
    if not isinstance(config, SynthConfig):
        raise ConfigError(f"make_pair: config must be a SynthConfig, got {type(config).__name__}")
    if overrides:
        names = {f.name for f in dataclasses.fields(SynthConfig)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ConfigError(f"make_pair: unknown SynthConfig field(s) {unknown}; known: {sorted(names)}")
        config = dataclasses.replace(config, **overrides)
    config.validate()
    t0 = time.perf_counter()
    seed = int(config.seed)
    streams = _streams(seed)
    scene = make_scene(seed, config)
    intr = Intrinsics.from_config(config)
    P1 = _place_camera1(scene, np.random.default_rng(streams["camera"]), config)
    src = scan(scene, P1, intr, np.random.default_rng(streams["noise_src"]), config, name=f"synth s{seed} src")
    path_streams = streams["motion"].spawn(config.max_paths)
    target = float(config.overlap)

    src_ov = _OverlapRef(src.xyz)

    def measure(path: _Path, s: float) -> tuple[float, float]:
        P2 = path.pose(s)
        tgt = scan(scene, P2, intr, np.random.default_rng(streams["noise_tgt"]), config, with_color=False)
        return src_ov.ratio(tgt.xyz, invert(P2) @ P1)

    n_evals = 0
    best: tuple[float, int, float, _Path, float] | None = None  # (|err|, path index, s, path, measured)
    for k in range(config.max_paths):
        path = _make_path(scene, P1, np.random.default_rng(path_streams[k]), config)
        cache: dict[float, float] = {}

        def g(s: float, k: int = k, path: _Path = path, cache: dict[float, float] = cache) -> float:
            nonlocal n_evals, best
            if s not in cache:
                n_evals += 1
                cache[s] = min(measure(path, s)) - target
                err = abs(cache[s])
                if best is None or err < best[0]:
                    best = (err, k, s, path, cache[s] + target)
            return cache[s]

        a, b = 0.0, 1.0
        fa, fb = g(a), g(b)
        if fa < 0 or fb > 0:  # the path cannot bracket the request
            if best is not None and best[0] <= _TOL_GOAL:
                break
            continue
        side = 0
        for _ in range(_MAX_EVALS):
            if best[0] <= _TOL_GOAL or b - a < 1e-4:
                break
            s = b - fb * (b - a) / (fb - fa)  # false position with the Illinois correction
            s = min(max(s, a + 0.02 * (b - a)), b - 0.02 * (b - a))
            fs = g(s)
            if fs > 0:
                a, fa = s, fs
                if side == 1:
                    fb *= 0.5
                side = 1
            else:
                b, fb = s, fs
                if side == -1:
                    fa *= 0.5
                side = -1
        if best[0] <= _TOL_ACCEPT:
            break
    if best is None or best[0] > _TOL_LAST:
        got = "nothing measurable" if best is None else f"closest measured {best[4]:.3f}"
        raise ConfigError(
            f"make_pair: overlap {target:.2f} cannot be reached for seed {seed} after "
            f"{config.max_paths} camera paths ({got}); try another seed or overlap"
        )
    _, path_index, s_best, path, _ = best
    P2 = path.pose(s_best)
    tgt = scan(scene, P2, intr, np.random.default_rng(streams["noise_tgt"]), config, name=f"synth s{seed} tgt")
    gains, offsets = _exposure(np.random.default_rng(streams["exposure"]), config.exposure_strength)
    if config.exposure_strength > 0:
        tgt.rgb = np.clip(tgt.rgb * gains.astype(np.float32) + offsets.astype(np.float32), 0.0, 1.0).astype(np.float32)
    T_gt = invert(P2) @ P1
    ov_src, ov_tgt = src_ov.ratio(tgt.xyz, T_gt)  # == overlap_ratio(src.xyz, tgt.xyz, T_gt)
    if abs(min(ov_src, ov_tgt) - target) > _TOL_LAST:  # cannot happen: same points as measured
        raise ConfigError(f"make_pair: final overlap {min(ov_src, ov_tgt):.3f} misses the request {target:.2f}")
    meta = {
        "dataset": "gegs synthetic",
        "seed": seed,
        "eval_seed": is_eval_seed(seed),
        "overlap_requested": target,
        "overlap_src": ov_src,
        "overlap_tgt": ov_tgt,
        "overlap": min(ov_src, ov_tgt),
        "overlap_bin": overlap_bin(min(ov_src, ov_tgt)),
        "intrinsics": intr.as_dict(),
        "voxel_size": float(config.voxel),
        "gt_kind": "exact (synthetic)",
        "has_rgb": True,
        "cam_to_world_src": P1.tolist(),
        "cam_to_world_tgt": P2.tolist(),
        "exposure_gain": (gains if config.exposure_strength > 0 else np.ones(3)).tolist(),
        "exposure_offset": (offsets if config.exposure_strength > 0 else np.zeros(3)).tolist(),
        "room_size": list(scene.size),
        "n_objects": len(scene.objects),
        "depth_noise": [float(config.depth_noise), float(config.depth_noise_quad)],
        "color_noise": float(config.color_noise),
        "search": {"path": path_index, "s": s_best, "evals": n_evals, **path.as_dict()},
        "n_src": len(src),
        "n_tgt": len(tgt),
        "gen_seconds": time.perf_counter() - t0,
    }
    return Pair(src, tgt, T_gt, meta, name=f"synth_ov{int(round(target * 100))}_s{seed}")


def demo_pair() -> Pair:
    """The app's built-in demo: a fixed-seed pair at 50% overlap, ~30-60k points per side."""
    return make_pair(SynthConfig(overlap=DEMO_OVERLAP, seed=DEMO_SEED))


def flat_wall_pair(seed: int = 0, n_points: int = 40_000, size: tuple[float, float] = (3.0, 2.0),
                   distance: float = 2.0, slide: tuple[float, float] = (0.06, -0.04), spin_deg: float = 2.0,
                   depth_noise: float = 0.001) -> tuple[Pair, np.ndarray]:
    """A textured flat wall scanned twice with different sampling: geometry alone cannot tell where
    on the wall the source sits (two translations and the in-plane rotation are free); color can.

    Returns the pair (T_gt = identity: both scans in one frame) and a start pose slid along the wall
    by ``slide`` (m) and spun by ``spin_deg`` about the wall's normal, for refinement tests.
    """
    rng = np.random.default_rng(seed)
    w, h = size
    sd = _seed_of(rng)

    def scan_wall(k: int) -> PointCloud:
        r = np.random.default_rng([seed, k])
        uv = (r.random((n_points, 2)) - 0.5) * np.array([w, h])
        xyz = np.c_[uv, distance + depth_noise * r.standard_normal(n_points)]
        p = np.c_[uv, np.zeros(n_points)]
        rgb = np.stack([0.15 + 0.7 * fbm(p, 1.2, sd + c, octaves=3) for c in range(3)], 1)
        return PointCloud(xyz.astype(np.float32), np.clip(rgb, 0, 1).astype(np.float32), name=f"wall_{k}")

    src, tgt = scan_wall(1), scan_wall(2)
    a = np.radians(spin_deg)
    c, s = np.cos(a), np.sin(a)
    center = np.array([0.0, 0.0, distance])
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    T0 = np.eye(4)
    T0[:3, :3] = R
    T0[:3, 3] = center - R @ center + np.array([slide[0], slide[1], 0.0])
    meta = {"dataset": "gegs synthetic flat wall", "seed": seed, "gt_kind": "exact (synthetic)", "has_rgb": True}
    return Pair(src, tgt, np.eye(4), meta, name=f"flat_wall_s{seed}"), T0
