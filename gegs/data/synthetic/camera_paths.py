"""Where the cameras go: the first camera placed looking into the room, the second moved along a seeded path.

Part of :mod:`gegs.data.synthetic` (its docstring describes the whole generator)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from gegs.data.synthetic.config import Intrinsics, SynthConfig
from gegs.data.synthetic.scene import Scene, _unit
from gegs.geometry.se3 import make_T


def look_at_cam_to_world(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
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
            pose = look_at_cam_to_world(eye, tgt, roll=rng.uniform(-0.05, 0.05))
            sc = _view_score(scene, pose, config)
            if sc > best_score:
                best, best_score = pose, sc
            if sc > 1.2:
                return pose
    if best is None:  # a degenerate room: stand in the middle looking along x
        eye = np.array([Lx / 2, Ly / 2, min(1.5, H - 0.4)])
        best = look_at_cam_to_world(eye, eye + np.array([1.0, 0.0, -0.4]))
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
