"""What a benchmark runs on: dataset specs -> :class:`PairRef` recipes -> pairs.

A :class:`PairRef` is small and picklable: a process-pool or Ray worker gets the recipe and loads the
pair itself (no clouds travel through the scheduler), and a resumed run recognises a pair by its id.

Specs (``gegs bench SPEC ...``):

- ``PATH.npz``, or a folder of ``.npz`` pairs: the uniform pair format (``shared/data/README.md``).
- ``shared``: the shared folder's real pairs with dataset ground truth and color (ICL-NUIM 0->4 clean /
  noisy, 7-Scenes 8->18, 8->57, 150->199), then ``7scenes-val`` (10 pairs per bin unless ``per_bin``).
- ``7scenes-val``: pairs of the 7-Scenes ``seq_0_499`` frames 400-499, every 5th frame, binned by overlap
  (3DMatch >= 30%, 3DLoMatch 10-30%). Frames 400-499 were never trained on (``gegs/weights/README.md``).
- ``7scenes``: the every-20th-frame index (``pair_index_every20.csv``, overlap >= 10%); its frames overlap
  the learned matcher's training frames (0-399), so it is not a held-out test for ``gegs``.
- ``rgbd:FOLDER``: any RGB-D folder ``gegs.data.rgbd`` reads (7-Scenes, ICL-NUIM layouts): every 5th
  frame, pairs up to 100 frames apart, binned by overlap.
- ``synth`` / ``synth:N``: N synthetic pairs per overlap bin (default 3; bins 10-30, 30-50, 50-70, 70-90%),
  seeds from 9100 (evaluation seeds: no training set uses them).
- ``3dmatch:ROOT`` / ``3dlomatch:ROOT``: Color3DMatch-style scene folders under ROOT (``cloud_bin_k.npy``,
  ``gt.log``, ``gt.info``), the benchmark's protocol: non-adjacent pairs, RMSE from ``gt.info``.
- ``kitti:ROOT`` or ``kitti:ROOT:PAIRS.txt``: KITTI odometry (``gegs.data.kitti``).

``per_bin`` keeps an evenly spaced subset (by overlap) of at most that many pairs per bin of each
RGB-D source.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gegs.errors import InputError
from gegs.geometry.neighbors import overlap_bin, overlap_ratio
from gegs.types import Pair

SHARED_REAL = ("icl_lr1_f0000_f0004_clean", "icl_lr1_f0000_f0004_noisy", "7scenes_redkitchen_f0008_f0018",
               "7scenes_redkitchen_f0008_f0057", "7scenes_redkitchen_f0150_f0199")
SYNTH_BINS = ((0.1, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 0.9))
SYNTH_SEED0 = 9100
VAL_FRAMES = (400, 499)  # 7-Scenes seq_0_499 frames never trained on
SHARED_PER_BIN = 10  # 'shared': 7scenes-val pairs per overlap bin (of 136 + 54), unless --per-bin says
RGBD_STRIDE = 5
RGBD_MAX_GAP = 100


@dataclass(frozen=True)
class PairRef:
    """A recipe for one benchmark pair.

    Attributes:
        id: unique and stable across runs ("dataset/name"): results are keyed by it.
        dataset: the source's label (a report groups by it).
        kind: "npz" | "rgbd" | "synth" | "3dmatch" | "kitti".
        args: what :func:`load` needs for that kind (paths as strings, ints, floats).
        bin: overlap bin ("3DMatch", "3DLoMatch", "below10") or "" when unknown.
        overlap: the smaller side's overlap under the ground truth, when known.
    """

    id: str
    dataset: str
    kind: str
    args: tuple
    bin: str = ""
    overlap: float | None = None
    extra: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "dataset": self.dataset, "kind": self.kind, "args": list(self.args),
                "bin": self.bin, "overlap": self.overlap, "extra": self.extra}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PairRef:
        return cls(d["id"], d["dataset"], d["kind"], tuple(d["args"]), d.get("bin", ""), d.get("overlap"),
                   dict(d.get("extra") or {}))


# ------------------------------------------------------------------------------------------ load
@functools.lru_cache(maxsize=4)
def _sequence(folder: str):
    from gegs.data.rgbd import RGBDSequence

    return RGBDSequence.detect(folder)


def load(ref: PairRef) -> Pair:
    """The pair a recipe names, with ``meta['bench_id']`` set (and the 3DMatch ``info`` when known)."""
    if ref.kind == "npz":
        from gegs.data.pairs import load_pair

        pair = load_pair(ref.args[0])
    elif ref.kind == "rgbd":
        from gegs.data.rgbd import make_pair

        folder, i, j = ref.args
        pair = make_pair(_sequence(folder), int(i), int(j), overlap=False)
    elif ref.kind == "synth":
        from gegs.data.synthetic import make_pair

        overlap, seed = ref.args
        pair = make_pair(overlap=float(overlap), seed=int(seed))
    elif ref.kind == "3dmatch":
        from gegs.data.threedmatch import Color3DMatchScene

        folder, i, j = ref.args
        scene = Color3DMatchScene(folder)
        e = next((e for e in scene.entries if e.i == int(i) and e.j == int(j)), None)
        if e is None:
            raise InputError(scene.gt_log, f"no gt.log entry '{i} {j}'", expected="the entry the run listed", got="none")
        pair = scene.pair(e)
    elif ref.kind == "kitti":
        from gegs.data.kitti import KittiOdometry

        root, seq, i, j = ref.args
        pair = KittiOdometry(root).pair(int(seq), int(i), int(j))
    else:
        raise InputError(ref.id, f"unknown pair kind {ref.kind!r}", expected="npz, rgbd, synth, 3dmatch or kitti",
                         got=ref.kind)
    pair.meta = {**pair.meta, "bench_id": ref.id, "overlap_bin": ref.bin or pair.meta.get("overlap_bin", "")}
    pair.name = ref.id.split("/", 1)[-1]
    return pair


# --------------------------------------------------------------------------------------- resolve
def resolve(specs: list[str], data_root: Path | None = None, per_bin: int | None = None) -> list[PairRef]:
    """Every spec's pairs, in order, ids unique (a pair named twice is kept once)."""
    out: dict[str, PairRef] = {}
    for spec in specs:
        for ref in _resolve_one(spec, data_root, per_bin):
            out.setdefault(ref.id, ref)
    return list(out.values())


def _need_root(data_root: Path | None, spec: str) -> Path:
    if data_root is None:
        from gegs.data import shared_data_dir

        data_root = shared_data_dir()
    if data_root is None:
        raise InputError(spec, "the shared data folder was not found", expected="$GEGS_SHARED_DATA or "
                         "../shared/data beside the repository (or --data)", got="none")
    return Path(data_root)


def _resolve_one(spec: str, data_root: Path | None, per_bin: int | None) -> list[PairRef]:
    kind, _, rest = spec.partition(":")
    if spec == "shared":
        root = _need_root(data_root, spec)
        refs = [_npz_ref(root / "pairs" / f"{n}.npz", "shared") for n in SHARED_REAL]
        return refs + _resolve_one("7scenes-val", root, per_bin or SHARED_PER_BIN)
    if spec == "7scenes-val":
        folder = _need_root(data_root, spec) / "7scenes_redkitchen" / "seq_0_499"
        return rgbd_refs(folder, "7scenes-val", frames=VAL_FRAMES, per_bin=per_bin)
    if spec == "7scenes":
        return seven_scenes_index_refs(_need_root(data_root, spec), per_bin=per_bin)
    if kind == "rgbd":
        return rgbd_refs(Path(rest), Path(rest).name, per_bin=per_bin)
    if kind == "synth" or spec == "synth":
        try:
            n = int(rest) if rest else 3
        except ValueError:
            raise InputError(spec, "bad synth spec", expected="synth or synth:N (pairs per bin)", got=spec) from None
        return synth_refs(n)
    if kind in ("3dmatch", "3dlomatch"):
        return threedmatch_refs(Path(rest), "3DLoMatch" if kind == "3dlomatch" else "3DMatch")
    if kind == "kitti":
        root, _, pairs = rest.partition(":")
        return kitti_refs(Path(root), Path(pairs) if pairs else None)
    p = Path(spec)
    if p.is_dir():
        files = sorted(p.glob("*.npz"))
        if not files:
            raise InputError(p, "no .npz pairs in the folder", expected="PAIR.npz files", got="none")
        return [_npz_ref(f, p.name) for f in files]
    if p.suffix == ".npz":
        if not p.is_file():
            raise InputError(p, "pair file not found", expected="an existing .npz", got="no such file")
        return [_npz_ref(p, "pairs")]
    raise InputError(spec, "unknown benchmark source", expected="PAIR.npz, a folder of them, shared, 7scenes-val, "
                     "7scenes, rgbd:FOLDER, synth[:N], 3dmatch:ROOT, 3dlomatch:ROOT or kitti:ROOT[:PAIRS.txt]",
                     got=spec)


def _npz_ref(path: Path, dataset: str) -> PairRef:
    from gegs.data.pairs import load_pair

    p = load_pair(path)
    if p.T_gt is None:
        raise InputError(path, "a benchmark pair needs ground truth", field="T_gt", expected="a 4x4 pose",
                         got="none")
    o = min(overlap_ratio(p.src.xyz, p.tgt.xyz, p.T_gt))
    return PairRef(f"{dataset}/{path.stem}", dataset, "npz", (str(Path(path).resolve()),), overlap_bin(o), round(o, 4),
                   {"gt_kind": str(p.meta.get("gt_kind", ""))})


def _per_bin(refs: list[PairRef], per_bin: int | None) -> list[PairRef]:
    if not per_bin:
        return refs
    out = []
    for b in dict.fromkeys(r.bin for r in refs):
        sel = sorted((r for r in refs if r.bin == b), key=lambda r: r.overlap or 0.0)
        idx = np.unique(np.linspace(0, len(sel) - 1, min(per_bin, len(sel))).round().astype(int))
        out += [sel[k] for k in idx]
    pos = {r.id: k for k, r in enumerate(refs)}
    return sorted(out, key=lambda r: pos[r.id])


def rgbd_refs(folder: Path, dataset: str, frames: tuple[int, int] | None = None, stride: int = RGBD_STRIDE,
              max_gap: int = RGBD_MAX_GAP, per_bin: int | None = None) -> list[PairRef]:
    """Pairs of an RGB-D folder's frames (every ``stride``-th, at most ``max_gap`` apart) whose overlap
    (3DMatch convention, 2.5 cm) is at least 10%, binned by it."""
    from gegs.data.rgbd import backproject

    seq = _sequence(str(Path(folder).resolve()))
    ids = [f for f in seq.frames if frames is None or frames[0] <= f <= frames[1]][::stride]
    from gegs.geometry.neighbors import voxel_downsample

    clouds = {f: voxel_downsample(backproject(seq, f)[0], None, 0.025)[0] for f in ids}
    refs = []
    for a, i in enumerate(ids):
        for j in ids[a + 1:]:
            if j - i > max_gap:
                break
            T = np.linalg.inv(seq.pose(j)) @ seq.pose(i)
            o = min(overlap_ratio(clouds[i], clouds[j], T, voxel=None))
            if o >= 0.1:
                refs.append(PairRef(f"{dataset}/f{i:04d}_f{j:04d}", dataset, "rgbd", (str(Path(folder).resolve()), i, j),
                                    overlap_bin(o), round(float(o), 4)))
    return _per_bin(refs, per_bin)


def seven_scenes_index_refs(root: Path, min_overlap: float = 0.1, per_bin: int | None = None) -> list[PairRef]:
    from gegs.data.rgbd import read_pair_index

    folder = Path(root) / "7scenes_redkitchen"
    refs = []
    for r in read_pair_index(folder / "pair_index_every20.csv"):
        o = min(r["overlap_src"], r["overlap_tgt"])
        if o >= min_overlap:
            i, j = int(r["src_frame"]), int(r["tgt_frame"])
            refs.append(PairRef(f"7scenes/f{i:04d}_f{j:04d}", "7scenes", "rgbd", (str(folder.resolve()), i, j),
                                overlap_bin(o), round(float(o), 4)))
    return _per_bin(refs, per_bin)


def synth_refs(per_bin: int) -> list[PairRef]:
    refs = []
    k = 0
    for lo, hi in SYNTH_BINS:
        for n in range(per_bin):
            ov = round(lo + (hi - lo) * (n + 0.5) / per_bin, 3)
            seed = SYNTH_SEED0 + k
            k += 1
            refs.append(PairRef(f"synth/ov{round(100 * ov):02d}_s{seed}", "synth", "synth", (ov, seed),
                                overlap_bin(ov), ov))
    return refs


def threedmatch_refs(root: Path, label: str) -> list[PairRef]:
    from gegs.data.threedmatch import Color3DMatchScene

    logs = sorted(Path(root).rglob("gt.log"))
    if not logs:
        raise InputError(root, "no gt.log found", expected="scene folders with gt.log and cloud_bin_k.npy", got="none")
    refs = []
    for log in logs:
        scene = Color3DMatchScene(log.parent)
        for e in scene.entries:
            if not scene.is_adjacent(e.i, e.j):
                refs.append(PairRef(f"{label}/{scene.name}/bin{e.j}_to_bin{e.i}", label, "3dmatch",
                                    (str(log.parent.resolve()), e.i, e.j), label))
    return refs


def kitti_refs(root: Path, pair_list: Path | None) -> list[PairRef]:
    from gegs.data.kitti import KittiOdometry, read_pair_list

    ds = KittiOdometry(root)
    pairs = read_pair_list(pair_list) if pair_list else ds.default_pairs()
    return [PairRef(f"kitti/{s:02d}_{i:06d}_{j:06d}", "kitti", "kitti", (str(Path(root).resolve()), s, i, j), "outdoor")
            for s, i, j in pairs]
