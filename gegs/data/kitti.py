"""KITTI odometry, the layout the paper's outdoor protocol reads (``gegs bench kitti:ROOT``).

Layout (the official ``data_odometry_velodyne`` + ``data_odometry_poses`` + ``data_odometry_calib``)::

    ROOT/sequences/08/velodyne/000000.bin   float32 x, y, z, reflectance per point (metres, LiDAR frame)
    ROOT/sequences/08/calib.txt             lines "P0: ...", ..., "Tr: 12 numbers" (LiDAR -> camera 0)
    ROOT/poses/08.txt                       per frame 12 numbers: camera 0's pose (3x4) in the sequence's world

Pose convention: the LiDAR pose of frame k is ``P_k @ Tr`` (``Tr`` as a 4x4), so the pair (src = frame
i, tgt = frame j) has ``T_gt = inv(P_j Tr) @ (P_i Tr)`` (maps src into tgt, GeGS' convention).

Pair list: a text file of ``seq i j`` lines (``#`` comments), the form the field's benchmark lists
reduce to; without one, :func:`default_pairs` makes Predator / GeoTransformer's test pairs (sequences
08-10, each frame paired with the first later frame at least 10 m away, then the walk restarts there).
Note that those works also refine the dataset poses with ICP before evaluating; we use the dataset
poses as they are (say so in a report: RTE at the 10-30 cm level is partly the poses' own error).

The clouds carry no color: KITTI's reflectance is not a color, so ``rgb`` is None (the pipeline's grey).
Malformed files raise :class:`~gegs.errors.InputError` naming the file and line.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from gegs.errors import InputError, clip_token
from gegs.geometry.se3 import RIGID_EXPECTED, rigid_problem
from gegs.types import Pair, PointCloud

TEST_SEQUENCES = (8, 9, 10)
MIN_DISTANCE = 10.0  # m between the frames of a pair (Predator / GeoTransformer)
MAX_BIN_BYTES = 64 * 2**20  # one scan is ~2 MB; a larger .bin is not a Velodyne scan


def _rows(path: Path, n: int, what: str) -> list[np.ndarray]:
    out = []
    for ln, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            v = np.array([float(x) for x in line.split()], dtype=np.float64)
        except ValueError:
            raise InputError(path, f"line {ln}: not numbers", field=what, expected=f"{n} numbers",
                             got=clip_token(line, 80)) from None
        if len(v) != n or not np.all(np.isfinite(v)):
            raise InputError(path, f"line {ln}: bad row", field=what, expected=f"{n} finite numbers",
                             got=clip_token(line, 80))
        out.append(v)
    return out


def _as4(v: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :4] = v.reshape(3, 4)
    return T


def read_poses(path: str | Path) -> np.ndarray:
    """``poses/XX.txt``: (K, 4, 4) camera-0 poses, one per frame."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "KITTI pose file not found", expected="poses/XX.txt", got="no such file")
    P = np.array([_as4(v) for v in _rows(path, 12, "pose")])
    for k, T in enumerate(P):
        problem = rigid_problem(T, 1e-3)
        if problem is not None:
            raise InputError(path, f"line {k + 1}: the pose is not a rigid transform", field="pose",
                             expected=f"{RIGID_EXPECTED} (tol 0.001)", got=problem)
    return P


def read_velo_to_cam(path: str | Path) -> np.ndarray:
    """``calib.txt``'s ``Tr`` (LiDAR -> camera 0) as a 4x4."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "KITTI calibration file not found", expected="sequences/XX/calib.txt",
                         got="no such file")
    for ln, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if line.startswith("Tr:"):
            vals = line.split(":", 1)[1].split()
            try:
                v = np.array([float(x) for x in vals], dtype=np.float64)
            except ValueError:
                v = np.array([])
            if len(v) != 12 or not np.all(np.isfinite(v)):
                raise InputError(path, f"line {ln}: bad Tr", field="Tr", expected="12 finite numbers",
                                 got=clip_token(line, 80))
            return _as4(v)
    raise InputError(path, "no Tr line", field="Tr", expected="a line 'Tr: 12 numbers'", got="none")


def read_scan(path: str | Path, name: str = "") -> PointCloud:
    """One ``velodyne/NNNNNN.bin``: float32 (x, y, z, reflectance) rows; points only (no color)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "KITTI scan not found", expected="velodyne/NNNNNN.bin", got="no such file")
    size = path.stat().st_size
    if size > MAX_BIN_BYTES or size % 16:
        raise InputError(path, "not a Velodyne scan", expected=f"float32 x, y, z, r rows (a multiple of 16 bytes, "
                         f"<= {MAX_BIN_BYTES >> 20} MiB)", got=f"{size} bytes")
    a = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    xyz = a[:, :3]
    ok = np.all(np.isfinite(xyz), axis=1)
    if ok.sum() < 3:
        raise InputError(path, "too few finite points", expected=">= 3", got=int(ok.sum()))
    return PointCloud(xyz[ok], None, name=name or path.stem)


class KittiOdometry:
    """A KITTI odometry root (``sequences/``, ``poses/``): poses, scans and test pairs."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not (self.root / "sequences").is_dir() or not (self.root / "poses").is_dir():
            raise InputError(self.root, "not a KITTI odometry folder", expected="sequences/ and poses/ inside",
                             got=sorted(p.name for p in self.root.iterdir())[:8] if self.root.is_dir() else "no folder")
        self._poses: dict[int, np.ndarray] = {}

    def sequences(self) -> list[int]:
        return sorted(int(p.stem) for p in (self.root / "poses").glob("*.txt") if p.stem.isdigit())

    def lidar_poses(self, seq: int) -> np.ndarray:
        """(K, 4, 4) LiDAR poses ``P_k @ Tr`` of sequence ``seq``."""
        if seq not in self._poses:
            P = read_poses(self.root / "poses" / f"{seq:02d}.txt")
            Tr = read_velo_to_cam(self.root / "sequences" / f"{seq:02d}" / "calib.txt")
            self._poses[seq] = P @ Tr
        return self._poses[seq]

    def scan_path(self, seq: int, k: int) -> Path:
        return self.root / "sequences" / f"{seq:02d}" / "velodyne" / f"{k:06d}.bin"

    def pair_T(self, seq: int, i: int, j: int) -> np.ndarray:
        P = self.lidar_poses(seq)
        for k in (i, j):
            if not 0 <= k < len(P):
                raise InputError(self.root / "poses" / f"{seq:02d}.txt", f"frame {k} has no pose",
                                 expected=f"0..{len(P) - 1}", got=k)
        return np.linalg.inv(P[j]) @ P[i]

    def pair(self, seq: int, i: int, j: int) -> Pair:
        """src = frame ``i``, tgt = frame ``j`` of sequence ``seq``."""
        T = self.pair_T(seq, i, j)
        src = read_scan(self.scan_path(seq, i), name=f"kitti{seq:02d}_{i:06d}")
        tgt = read_scan(self.scan_path(seq, j), name=f"kitti{seq:02d}_{j:06d}")
        meta = {"dataset": "KITTI odometry", "sequence": seq, "src_frame": i, "tgt_frame": j,
                "gt_kind": "dataset_gt (poses/XX.txt, not ICP-refined)", "has_rgb": False,
                "distance_m": float(np.linalg.norm(T[:3, 3])), "outdoor": True}
        return Pair(src, tgt, T, meta, name=f"kitti{seq:02d}_{i:06d}_{j:06d}")

    def default_pairs(self, sequences=TEST_SEQUENCES, min_distance: float = MIN_DISTANCE) -> list[tuple[int, int, int]]:
        """Predator / GeoTransformer's test pairs: per sequence, walk the frames and pair each frame
        with the first later one whose LiDAR position is at least ``min_distance`` away."""
        out = []
        for seq in sequences:
            if not (self.root / "poses" / f"{seq:02d}.txt").is_file():
                continue
            P = self.lidar_poses(seq)
            pos = P[:, :3, 3]
            i = 0
            while i < len(P):
                d = np.linalg.norm(pos[i + 1:] - pos[i], axis=1)
                far = np.nonzero(d >= min_distance)[0]
                if not len(far):
                    break
                j = i + 1 + int(far[0])
                if self.scan_path(seq, i).is_file() and self.scan_path(seq, j).is_file():
                    out.append((seq, i, j))
                i = j
        return out


def read_pair_list(path: str | Path) -> list[tuple[int, int, int]]:
    """A ``seq i j`` per line (``#`` starts a comment)."""
    path = Path(path)
    out = []
    for ln, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 3 or not all(p.isdigit() for p in parts):
            raise InputError(path, f"line {ln}: bad pair", expected="'seq i j' (three non-negative integers)",
                             got=clip_token(line, 80))
        out.append(tuple(int(p) for p in parts))
    return out


def kitti_pairs(root: str | Path, pair_list: str | Path | None = None) -> Iterator[Pair]:
    """Every pair of ``pair_list`` (or the default test pairs), loaded as it is yielded."""
    ds = KittiOdometry(root)
    for seq, i, j in (read_pair_list(pair_list) if pair_list else ds.default_pairs()):
        yield ds.pair(seq, i, j)
