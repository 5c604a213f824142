"""Training and validation scans with ground-truth pairs, from three kinds of data, cached on disk.

- RGB-D frame folders (7-Scenes layout, e.g. ``shared/data/7scenes_redkitchen/seq_0_499``): every frame
  of a range becomes a scan (back-projected at 1 cm as the benchmark pairs are); candidate pairs are all
  frames within ``max_gap`` of each other, their overlap measured by the 3DMatch convention on the
  cached 2.5 cm level (3.75 cm radius, smaller side) from the dataset poses.
- The synthetic generator (``gegs.data.synthetic``), training seeds only (< 9000), each pair at an
  overlap drawn uniformly from the training range.
- 3DMatch / Color3DMatch scene folders (``cloud_bin_k.npy`` or ``.ply`` fragments + ``gt.log``), so a
  user with those datasets trains on the paper's protocol: ``gegs train --data PATH``.

A :class:`ScanSet` is cached as one ``.npz`` in the cache folder, keyed by what produced it, so a resumed
or repeated run does not redo the preprocessing.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gegs.config import RegistrationConfig
from gegs.files import atomic_write
from gegs.model.inputs import ScanFeatures
from gegs.types import PointCloud


@dataclass
class ScanSet:
    """Scans and ground-truth pairs among them.

    pairs (P, 2) int: (src view, tgt view); T (P, 4, 4): src -> tgt; overlap (P,): smaller side.
    Each view has ``variants`` scans (``scans[view * variants + v]``): variant 0 is the view as
    captured; the others are re-captures (issue #20: augmentation the network sees): the raw cloud
    with fresh depth noise along the viewing rays, moved by a random rigid ``A[scan]`` (which also
    shifts the voxel grids) and preprocessed again, so superpoints, FPFH and Gaussians differ from
    variant to variant. A scan's points are in its view's frame moved by ``A``.
    """

    name: str
    scans: list[ScanFeatures]
    pairs: np.ndarray
    T: np.ndarray
    overlap: np.ndarray
    variants: int = 1
    A: np.ndarray | None = None  # (len(scans), 4, 4)

    def select(self, keep: np.ndarray) -> ScanSet:
        return ScanSet(self.name, self.scans, self.pairs[keep], self.T[keep], self.overlap[keep], self.variants,
                       self.A)

    def view_pair(self, k: int, rng: np.random.Generator | None = None
                  ) -> tuple[ScanFeatures, ScanFeatures, np.ndarray, str]:
        """Pair ``k`` as (src scan, tgt scan, T src -> tgt, name): variant 0 without ``rng``, else a
        random variant of each view."""
        a, b = (int(x) for x in self.pairs[k])
        V = self.variants
        va = vb = 0
        if rng is not None and V > 1:
            va, vb = (int(x) for x in rng.integers(V, size=2))
        ia, ib = a * V + va, b * V + vb
        T = np.asarray(self.T[k], dtype=np.float64)
        if self.A is not None:
            T = self.A[ib] @ T @ np.linalg.inv(self.A[ia])
        return self.scans[ia], self.scans[ib], T, f"{self.name}:{a}.{va}-{b}.{vb}"

    def save(self, path: Path) -> None:
        d: dict[str, np.ndarray] = {"pairs": self.pairs, "T": self.T, "overlap": self.overlap,
                                    "n": np.array(len(self.scans)), "name": np.array(self.name),
                                    "variants": np.array(self.variants)}
        if self.A is not None:
            d["A"] = self.A
        for k, s in enumerate(self.scans):
            d.update(s.to_npz_dict(f"s{k}_"))
        atomic_write(path, lambda f: np.savez(f, **d))

    @classmethod
    def load(cls, path: Path) -> ScanSet:
        with np.load(path) as d:
            scans = [ScanFeatures.from_npz(d, f"s{k}_") for k in range(int(d["n"]))]
            return cls(str(d["name"]), scans, d["pairs"], d["T"], d["overlap"], int(d["variants"]),
                       d["A"] if "A" in d.files else None)


def scan_features(cloud: PointCloud, reg: RegistrationConfig) -> ScanFeatures:
    """Preprocess one scan exactly as inference does (``build_superpoints`` + the point level)."""
    from gegs.model import inputs
    from gegs.registration.superpoints import build_superpoints

    sc = build_superpoints(cloud, reg.preprocess, reg.superpoints)
    return inputs.scan_features(sc, point_voxel=reg.model.point_voxel, patch_size=reg.model.patch_size)


def cache_dir(folder: str = "") -> Path:
    p = Path(folder) if folder else Path(os.environ.get("GEGS_CACHE", Path.home() / ".cache" / "gegs" / "train"))
    p.mkdir(parents=True, exist_ok=True)
    return p


def _key(kind: str, params: dict, reg: RegistrationConfig) -> str:
    rel = {"pre": reg.preprocess.voxel, "sp": reg.superpoints.voxel, "patch": reg.superpoints.patch_size,
           "lam": reg.superpoints.normal_lambda, "pv": reg.model.point_voxel, "pp": reg.model.patch_size, "v": 3}
    h = hashlib.sha1(json.dumps([kind, params, rel], sort_keys=True, default=str).encode()).hexdigest()[:12]
    return f"{kind}_{h}"


def _cached(kind: str, params: dict, reg: RegistrationConfig, cache: str, build) -> ScanSet:
    path = cache_dir(cache) / f"{_key(kind, params, reg)}.npz"
    if path.exists():
        try:
            return ScanSet.load(path)
        except Exception:  # a torn or stale cache file is rebuilt, never trusted
            path.unlink(missing_ok=True)
    s = build()
    s.save(path)
    return s


def _map(fn, items, workers: int):
    if workers <= 1 or len(items) < 4:
        return [fn(x) for x in items]
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers) as pool:
        return pool.map(fn, items, chunksize=max(1, len(items) // (4 * workers)))


def _min_overlap(a: np.ndarray, b: np.ndarray, T: np.ndarray) -> float:
    """3DMatch-convention overlap (smaller side) of clouds already at the 2.5 cm level."""
    from gegs.geometry.neighbors import overlap_ratio

    return min(overlap_ratio(a, b, T, voxel=None))


# ----------------------------------------------------------------------------------- RGB-D frames
def kinect_noise(xyz: np.ndarray, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """Extra axial noise of a Kinect-like sensor along each point's viewing ray (camera-frame points):
    sigma(z) = scale * (0.0012 + 0.0019 (z - 0.4)^2) m (Nguyen et al. 2012)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    z = np.abs(xyz[:, 2])
    sigma = scale * (0.0012 + 0.0019 * (z - 0.4) ** 2)
    r = np.linalg.norm(xyz, axis=1)
    dz = sigma * rng.standard_normal(len(xyz))
    return (xyz * (1.0 + dz / np.maximum(z, 1e-6) * z / np.maximum(r, 1e-6))[:, None]).astype(np.float32)


def recapture(cloud: PointCloud, rng: np.random.Generator) -> tuple[PointCloud, np.ndarray]:
    """A re-capture of a camera-frame cloud: fresh depth noise, then a random rigid motion ``A`` (any
    rotation, a translation that also moves every voxel grid's offset). Returns (cloud, A)."""
    from gegs.geometry.se3 import apply, make_T, random_rotation

    xyz = kinect_noise(cloud.xyz, rng)
    A = make_T(random_rotation(rng, np.pi * rng.random()), rng.uniform(-1.0, 1.0, 3))
    return PointCloud(apply(A, xyz.astype(np.float64)).astype(np.float32), cloud.rgb, cloud.name), A


def _frame_job(args):
    folder, i, reg_dict, variants = args
    from gegs.data.rgbd import RGBDSequence, frame_cloud

    seq = RGBDSequence.detect(folder)
    reg = RegistrationConfig.from_dict(reg_dict)
    from gegs.geometry.neighbors import voxel_downsample

    cloud = frame_cloud(seq, i, voxel=None)  # every pixel: a re-capture is voxelized anew
    base = PointCloud(*voxel_downsample(cloud.xyz, cloud.rgb, 0.01), cloud.name)  # = frame_cloud(voxel=0.01)
    out = [(scan_features(base, reg), np.eye(4))]
    rng = np.random.default_rng([int(i), 31])
    for _ in range(1, variants):
        c, A = recapture(cloud, rng)
        xyz, rgb = voxel_downsample(c.xyz, c.rgb, 0.01)
        out.append((scan_features(PointCloud(xyz, rgb, c.name), reg), A))
    return out


def rgbd_frames(folder: str | Path, first: int, last: int, reg: RegistrationConfig, *, stride: int = 1,
                max_gap: int = 150, pair_stride: int = 1, cache: str = "", workers: int = 2,
                variants: int = 1) -> ScanSet:
    """Frames ``first..last`` (every ``stride``-th) of an RGB-D folder, and their pairs (i < j, j - i <=
    ``max_gap`` frames, every ``pair_stride``-th partner) with overlap > 0; ``variants`` scans per
    frame (:class:`ScanSet`: the first as captured, the others re-captured)."""
    from gegs.data.rgbd import RGBDSequence

    folder = str(Path(folder).resolve())
    seq = RGBDSequence.detect(folder)
    ids = [f for f in seq.frames if first <= f <= last][::stride]
    params = {"folder": folder, "ids": ids, "gap": max_gap, "ps": pair_stride, "variants": int(variants)}

    def build() -> ScanSet:
        per_frame = _map(_frame_job, [(folder, i, reg.to_dict(), int(variants)) for i in ids], workers)
        scans = [f for fr in per_frame for f, _ in fr]
        A = np.array([a for fr in per_frame for _, a in fr]).reshape(-1, 4, 4)
        V = int(variants)
        poses = [seq.pose(i) for i in ids]
        pairs, Ts, ovs = [], [], []
        for a in range(len(ids)):
            for b in range(a + 1, len(ids), pair_stride):
                if ids[b] - ids[a] > max_gap:
                    break
                T = np.linalg.inv(poses[b]) @ poses[a]
                o = _min_overlap(scans[a * V].dense, scans[b * V].dense, T)
                if o > 0:
                    pairs.append((a, b))
                    Ts.append(T)
                    ovs.append(o)
        return ScanSet(Path(folder).name, scans, np.array(pairs, np.int64).reshape(-1, 2),
                       np.array(Ts).reshape(-1, 4, 4), np.array(ovs, np.float32), V, A)

    return _cached("rgbd", params, reg, cache, build)


# ----------------------------------------------------------------------------------- synthetic
def _synth_job(args):
    seed, overlap, reg_dict, sensor = args
    from gegs.data.synthetic import is_eval_seed, make_pair, training_pair

    if is_eval_seed(seed):
        raise ValueError(f"seed {seed} is reserved for evaluation")
    reg = RegistrationConfig.from_dict(reg_dict)
    p = training_pair(seed, overlap) if sensor else make_pair(overlap=overlap, seed=seed)
    if p is None:  # ambiguous by construction or out of reach: skipped
        return None
    return scan_features(p.src, reg), scan_features(p.tgt, reg), p.T_gt


def synthetic(n: int, reg: RegistrationConfig, *, min_overlap: float = 0.1, max_overlap: float = 0.9,
              seed0: int = 0, cache: str = "", workers: int = 2, sensor: bool = True, chunk: int = 100,
              split: str = "train") -> ScanSet:
    """Synthetic pairs of seeds ``seed0..seed0+n-1`` (training seeds only: below 5000, the selection
    seeds 5000-5999 and evaluation seeds >= 9000 are refused), overlap uniform in the range. With
    ``sensor`` each seed draws its own camera, sensor and room and ambiguous pairs are dropped
    (:func:`gegs.data.synthetic.training_pair`), so fewer than ``n`` pairs may come back. Cached in
    chunks of ``chunk`` seeds, so a longer list reuses the chunks it shares with a shorter one.
    ``split='select'`` takes the checkpoint-selection seeds instead (``seed0`` counts from 5000)."""
    from gegs.data.synthetic import SELECTION_SEEDS

    if split == "select":
        seed0 += SELECTION_SEEDS.start
        lo, hi = SELECTION_SEEDS.start, SELECTION_SEEDS.stop
    elif split == "train":
        lo, hi = 0, SELECTION_SEEDS.start
    else:
        raise ValueError(f"split must be 'train' or 'select', got {split!r}")
    if seed0 < lo or seed0 + n > hi:
        raise ValueError(f"synthetic {split} seeds must lie in [{lo}, {hi}): seeds < {SELECTION_SEEDS.start} train, "
                         f"{SELECTION_SEEDS.start}-{SELECTION_SEEDS.stop - 1} select checkpoints, >= 9000 report")
    parts = []
    for c0 in range(seed0, seed0 + n, chunk):
        seeds = range(c0, min(c0 + chunk, seed0 + n))
        rng = np.random.default_rng(12345 + c0)
        jobs = [(s, round(float(rng.uniform(max(min_overlap, 0.1), min(max_overlap, 0.9))), 3), reg.to_dict(), sensor)
                for s in seeds]

        def build(jobs=jobs) -> ScanSet:
            out = [o for o in _map(_synth_job, jobs, workers) if o is not None]
            scans = [s for a, b, _ in out for s in (a, b)]
            Ts = np.array([T for _, _, T in out]).reshape(-1, 4, 4)
            pairs = np.array([(2 * k, 2 * k + 1) for k in range(len(out))], np.int64).reshape(-1, 2)
            ovs = np.array([_min_overlap(scans[a].dense, scans[b].dense, T) for (a, b), T in zip(pairs, Ts)],
                           np.float32)
            return ScanSet("synthetic", scans, pairs, Ts, ovs)

        parts.append(_cached("synth", {"jobs": [j[:2] for j in jobs], "sensor": sensor}, reg, cache, build))
    return concat("synthetic", parts)


def concat(name: str, sets: list[ScanSet]) -> ScanSet:
    """One ScanSet of several with one variant per view (synthetic chunks)."""
    scans, pairs, Ts, ovs = [], [], [], []
    for s in sets:
        pairs.append(np.asarray(s.pairs).reshape(-1, 2) + len(scans))
        scans += s.scans
        Ts.append(np.asarray(s.T).reshape(-1, 4, 4))
        ovs.append(np.asarray(s.overlap, np.float32))
    cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape)  # noqa: E731
    return ScanSet(name, scans, cat(pairs, (0, 2)).astype(np.int64), cat(Ts, (0, 4, 4)), cat(ovs, (0,)))


# ----------------------------------------------------------------------------------- 3DMatch layouts
def _fragment_job(args):
    path, reg_dict = args
    from gegs.io import read_cloud

    return scan_features(read_cloud(path), RegistrationConfig.from_dict(reg_dict))


def threedmatch(root: str | Path, reg: RegistrationConfig, *, cache: str = "", workers: int = 2) -> ScanSet:
    """Every scene folder under ``root`` (itself included) holding ``gt.log`` and ``cloud_bin_k``
    fragments (.npy as Color3DMatch ships them, or .ply/.pcd). Pairs follow ``gt.log``: src =
    ``cloud_bin_j``, tgt = ``cloud_bin_i``, ``T`` = the logged matrix (j into i)."""
    from gegs.data.threedmatch import log_entry_to_pair_T, read_gt_log

    root = Path(root).resolve()
    logs = sorted(root.rglob("gt.log"))
    if not logs:
        from gegs.errors import InputError

        raise InputError(root, "no gt.log found", expected="scene folders with gt.log and cloud_bin_*.npy|ply",
                         got="none")
    scan_paths: list[Path] = []
    entries = []
    for log in logs:
        for e in read_gt_log(log):
            ids = []
            for k in (e.j, e.i):
                cands = [log.parent / f"cloud_bin_{k}{ext}" for ext in (".npy", ".ply", ".pcd")]
                p = next((c for c in cands if c.exists()), None)
                if p is None:
                    break
                if p not in scan_paths:
                    scan_paths.append(p)
                ids.append(scan_paths.index(p))
            if len(ids) == 2:
                entries.append((ids[0], ids[1], log_entry_to_pair_T(e)))
    params = {"root": str(root), "files": [str(p) for p in scan_paths]}

    def build() -> ScanSet:
        scans = _map(_fragment_job, [(str(p), reg.to_dict()) for p in scan_paths], workers)
        pairs = np.array([(a, b) for a, b, _ in entries], np.int64).reshape(-1, 2)
        Ts = np.array([T for _, _, T in entries]).reshape(-1, 4, 4)
        ovs = np.array([_min_overlap(scans[a].dense, scans[b].dense, T) for (a, b), T in zip(pairs, Ts)], np.float32)
        return ScanSet(root.name, scans, pairs, Ts, ovs)

    return _cached("3dmatch", params, reg, cache, build)
