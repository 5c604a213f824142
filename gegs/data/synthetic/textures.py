"""Procedural noise and textures, evaluated at 3D hit points (vectorized numpy).

Part of :mod:`gegs.data.synthetic` (its docstring describes the whole generator)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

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
