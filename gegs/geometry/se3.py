"""SE(3) helpers on 4x4 numpy matrices (float64).

Torch versions for the differentiable fine stage live beside the optimizer; these are for I/O,
data generation and metrics.
"""

from __future__ import annotations

import numpy as np


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Build a 4x4 rigid transform from a 3x3 rotation and a 3-vector."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (exact, no general matrix inverse)."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def apply(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points, keeping the input dtype."""
    T = np.asarray(T, dtype=np.float64)
    out = np.asarray(xyz, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    return out.astype(np.asarray(xyz).dtype, copy=False)



def displacement_rms(Ts: np.ndarray, T: np.ndarray, xyz: np.ndarray) -> np.ndarray | float:
    """How far apart two poses put the points ``xyz`` (N, 3): the RMS of ||Ts x - T x|| (m), for one pose
    ``Ts`` (4, 4) -> float or a batch (B, 4, 4) -> (B,)."""
    Ts, T = np.asarray(Ts, dtype=np.float64), np.asarray(T, dtype=np.float64)
    x = np.asarray(xyz, dtype=np.float64)
    one = Ts.ndim == 2
    Ts = Ts[None] if one else Ts
    d = x @ (Ts[:, :3, :3] - T[None, :3, :3]).transpose(0, 2, 1) + (Ts[:, None, :3, 3] - T[None, None, :3, 3])
    r = np.sqrt((d * d).sum(2).mean(1))
    return float(r[0]) if one else r

def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: axis-angle vector (3,) -> rotation matrix."""
    w = np.asarray(w, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def rotation_angle(R: np.ndarray) -> float:
    """Geodesic angle of a rotation matrix in radians (clipped for numerical safety)."""
    c = (np.trace(np.asarray(R, dtype=np.float64)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def random_rotation(rng: np.random.Generator, angle_rad: float) -> np.ndarray:
    """A rotation by exactly ``angle_rad`` about a uniformly random axis."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return so3_exp(axis * angle_rad)


def perturb(T: np.ndarray, rng: np.random.Generator, angle_deg: float, trans_m: float) -> np.ndarray:
    """Left-perturb ``T`` by a rotation of ``angle_deg`` (random axis, about the origin) and a
    translation of length ``trans_m`` (random direction)."""
    d = rng.normal(size=3)
    d *= trans_m / np.linalg.norm(d)
    return make_T(random_rotation(rng, np.deg2rad(angle_deg)), d) @ np.asarray(T, dtype=np.float64)


RIGID_EXPECTED = "orthonormal R with det +1 and last row 0 0 0 1"


def rigid_problem(T: np.ndarray, tol: float = 1e-4) -> str | None:
    """What keeps ``T`` from being a finite 4x4 proper rigid transform (orthonormal R, det +1, last row
    0 0 0 1, each to within ``tol``), as the ``got`` text of an error; None when it is one.

    The one rigidity check (:func:`is_rigid` is ``rigid_problem(T, tol) is None``); the callers raise
    their own error with it, e.g. ``InputError(path, "... is not rigid", expected=f"{RIGID_EXPECTED}
    (tol {tol:g})", got=problem)``. ``gegs.io.read_transform`` keeps its own, stricter per-part checks.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        return f"shape {T.shape}"
    if not np.all(np.isfinite(T)):
        return f"{int((~np.isfinite(T)).sum())} non-finite values"
    R = T[:3, :3]
    det = float(np.linalg.det(R))
    if (np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(det - 1.0) < tol
            and np.allclose(T[3], [0, 0, 0, 1], atol=tol)):
        return None
    orth = float(np.abs(R.T @ R - np.eye(3)).max())
    return f"max|R^T R - I| {orth:.3g}, det {det:.6g}, last row {T[3].tolist()}"


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    """True when T is a finite 4x4 proper rigid transform (orthonormal R, det +1, last row 0 0 0 1)."""
    return rigid_problem(T, tol) is None


def quat_from_R(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z), w >= 0, of rotation matrices: (3, 3) -> (4,), (..., 3, 3) -> (..., 4).

    GeGS's one rotation -> quaternion conversion and its one order, wxyz (viser's; the Gaussians'
    ``quats``). rerun's xyzw is made from it at the rerun call (``gegs.recording.wxyz_to_xyzw``).
    Shepperd's method, vectorized: each matrix takes the branch of its largest of trace, R00, R11, R22,
    so no component is found by a square root of a difference near 0 (accurate at every angle).
    """
    R = np.asarray(R, dtype=np.float64)
    M = R.reshape(-1, 3, 3)
    m00, m11, m22 = M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]
    tr = m00 + m11 + m22
    b0 = tr > 0
    b1 = ~b0 & (m00 > m11) & (m00 > m22)
    b2 = ~b0 & ~b1 & (m11 > m22)
    b3 = ~(b0 | b1 | b2)
    q = np.empty((len(M), 4))
    m = M[b0]
    s = np.sqrt(m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2] + 1.0) * 2
    q[b0] = np.stack([0.25 * s, (m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s,
                      (m[:, 1, 0] - m[:, 0, 1]) / s], -1)
    m = M[b1]
    s = np.sqrt(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2]) * 2
    q[b1] = np.stack([(m[:, 2, 1] - m[:, 1, 2]) / s, 0.25 * s, (m[:, 0, 1] + m[:, 1, 0]) / s,
                      (m[:, 0, 2] + m[:, 2, 0]) / s], -1)
    m = M[b2]
    s = np.sqrt(1.0 + m[:, 1, 1] - m[:, 0, 0] - m[:, 2, 2]) * 2
    q[b2] = np.stack([(m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 0, 1] + m[:, 1, 0]) / s, 0.25 * s,
                      (m[:, 1, 2] + m[:, 2, 1]) / s], -1)
    m = M[b3]
    s = np.sqrt(1.0 + m[:, 2, 2] - m[:, 0, 0] - m[:, 1, 1]) * 2
    q[b3] = np.stack([(m[:, 1, 0] - m[:, 0, 1]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s,
                      (m[:, 1, 2] + m[:, 2, 1]) / s, 0.25 * s], -1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def quat_to_R(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions (w, x, y, z) (normalized first): (4,) -> (3, 3), (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def hat(w: np.ndarray) -> np.ndarray:
    """3-vector -> skew-symmetric matrix with hat(w) @ x == cross(w, x)."""
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=np.float64)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential map of a twist xi = (omega, v) (rotation first) -> 4x4 (paper eq. 12-13)."""
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    w, v = xi[:3], xi[3:]
    th = float(np.linalg.norm(w))
    W = hat(w)
    if th < 1e-10:
        Vm = np.eye(3) + 0.5 * W
    else:
        Vm = np.eye(3) + (1 - np.cos(th)) / th**2 * W + (th - np.sin(th)) / th**3 * (W @ W)
    return make_T(so3_exp(w), Vm @ v)
