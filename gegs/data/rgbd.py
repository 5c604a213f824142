"""RGB-D frames + intrinsics + camera-to-world poses -> colored point-cloud pairs.

This follows the recipe that made the RGB-D pairs of ``shared/data/pairs`` (``shared/data/README.md``,
"How the pairs were made") and reproduces them bit for bit:

1. back-project every depth pixel with ``0.1 m < z < depth_max`` (4 m), depth = ``uint16 / 1000`` in
   float64, OpenCV camera convention (x right, y down, z forward): ``x = (u - cx) z / fx``,
   ``y = (v - cy) z / fy``;
2. color of the same pixel, ``uint8 / 255`` (float32);
3. Open3D ``voxel_down_sample`` at 1 cm, averaging positions and colors
   (:func:`gegs.geometry.neighbors.voxel_downsample`);
4. ``T_gt = inv(P_tgt) @ P_src`` from the camera-to-world poses (maps src camera into tgt camera).

Overlap (``meta["overlap_src"/"overlap_tgt"]``) follows the 3DMatch convention used by
``7scenes_redkitchen/pair_index_every20.csv``: the **full-resolution** back-projected points
(same depth range) voxelized directly at 2.5 cm, a 3.75 cm radius under ``T_gt``. That reproduces every
one of the csv's 228 rows to its 3 printed decimals; computing it from the 1 cm clouds instead (voxelized
again at 2.5 cm) differs by up to 0.011.

Layouts recognised by :meth:`RGBDSequence.detect`:

- ``"7scenes"``: ``frame-XXXXXX.{color.png|color.jpg, depth.png, pose.txt}`` (in the folder or its
  ``frames/`` subfolder; PNG color preferred) and ``camera-intrinsics.txt`` (3x3) beside them or one level
  up. GT: the per-frame ``pose.txt`` (dataset GT).
- ``"icl_nuim_noisy"``: Open3D's ``SampleRedwoodRGBDImages`` (ICL-NUIM livingroom1 ``sample5_noisy``):
  ``color/NNNNN.jpg``, ``depth/NNNNN.png``, ``trajectory.log`` (Redwood ``.log``, dataset GT) and
  ``camera_primesense.json`` (Open3D ``PinholeCameraIntrinsic``; column-major ``intrinsic_matrix``).
- ``"icl_nuim_clean_micro"``: Open3D's ``livingroom1_clean_micro``: ``image/NNNNN.jpg``,
  ``depth/NNNNN.png``, ``trajectory_open3d_pipeline.log`` (an Open3D pipeline estimate: pseudo GT);
  PrimeSense intrinsics fx = fy = 525, cx = 319.5, cy = 239.5 (or a ``camera_primesense.json`` if present).
"""

from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from gegs.errors import InputError, clip_token, exception_line
from gegs.geometry.neighbors import overlap_bin, overlap_ratio, voxel_downsample
from gegs.geometry.se3 import RIGID_EXPECTED, rigid_problem
from gegs.types import CAMERA_FRAME, Pair, PointCloud

DEPTH_MIN = 0.1
"""Depth pixels at or below this (metres) are invalid (the recipe's ``0.1 m < z``)."""
DEPTH_MAX = 4.0
VOXEL = 0.01
DEPTH_SCALE = 1000.0
POSE_TOL = 1e-3

SEVEN_SCENES = "7scenes"
ICL_NOISY = "icl_nuim_noisy"
ICL_CLEAN_MICRO = "icl_nuim_clean_micro"
LAYOUTS = (SEVEN_SCENES, ICL_NOISY, ICL_CLEAN_MICRO)

class Intrinsics(NamedTuple):
    """Pinhole intrinsics in pixels (used for both color and depth)."""

    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


PRIMESENSE = Intrinsics(525.0, 525.0, 319.5, 239.5)
SEVEN_SCENES_DEFAULT = Intrinsics(585.0, 585.0, 320.0, 240.0)

_7S_DEPTH = re.compile(r"^frame-(\d+)\.depth\.png$")
_NUM_STEM = re.compile(r"^(\d+)$")

# Provenance strings of the shared pairs (so meta of rebuilt pairs matches theirs).
_DATASET = {
    ICL_NOISY: "Augmented ICL-NUIM livingroom1 (Open3D SampleRedwoodRGBDImages)",
    ICL_CLEAN_MICRO: "Augmented ICL-NUIM livingroom1, clean depth (Open3D livingroom1_clean_micro)",
}
_GT_KIND = {
    SEVEN_SCENES: "dataset_gt (7-Scenes KinectFusion-based pose.txt)",
    ICL_NOISY: "dataset_gt (trajectory.log)",
    ICL_CLEAN_MICRO: "pseudo_gt (Open3D reconstruction-system trajectory estimate, not dataset GT)",
}


# ------------------------------------------------------------------------------- file readers
def _check_pose(T: np.ndarray, source: str | Path, what: str) -> np.ndarray:
    if T.shape != (4, 4):
        raise InputError(source, f"{what} has the wrong shape", expected="a 4x4 matrix", got=str(T.shape))
    if not np.all(np.isfinite(T)):
        raise InputError(source, f"{what} has NaN/Inf entries (tracking lost?)",
                         expected="a finite rigid 4x4", got="non-finite values")
    problem = rigid_problem(T, POSE_TOL)
    if problem is not None:
        raise InputError(source, f"{what} is not rigid", expected=f"{RIGID_EXPECTED} (tol {POSE_TOL:g})", got=problem)
    return T


def read_trajectory_log(path: str | Path) -> dict[int, np.ndarray]:
    """Read an Open3D/Redwood trajectory ``.log``: per frame a line ``i i i+1`` then a 4x4
    camera-to-world pose. Returns ``{frame id (the first number): 4x4 float64}``.

    Raises:
        InputError: malformed lines (with the line number), a repeated frame id, a non-rigid pose.
    """
    from gegs.data.threedmatch import read_log_blocks

    path = Path(path)
    out: dict[int, np.ndarray] = {}
    for (i, _j, _n), T, ln in read_log_blocks(path, 4, "trajectory .log"):
        if i in out:
            raise InputError(path, f"line {ln}: frame {i} appears twice", expected="one pose per frame",
                             got="a second block")
        out[i] = _check_pose(T, path, f"line {ln}: pose of frame {i}")
    return out


def read_intrinsics_txt(path: str | Path) -> Intrinsics:
    """A 3x3 intrinsics matrix in a text file (7-Scenes ``camera-intrinsics.txt``)."""
    path = Path(path)
    try:
        K = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (ValueError, OSError) as err:
        raise InputError(path, "cannot parse intrinsics", expected="a 3x3 matrix of numbers",
                         got=exception_line(err, 120)) from None
    if K.shape != (3, 3):
        raise InputError(path, "intrinsics matrix has the wrong shape", expected="(3, 3)", got=str(K.shape))
    return _check_intrinsics(Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2]), path)


def read_intrinsics_json(path: str | Path) -> Intrinsics:
    """Open3D ``PinholeCameraIntrinsic`` JSON: ``intrinsic_matrix`` is the 3x3 in column-major order,
    so fx, fy, cx, cy are its elements 0, 4, 6, 7."""
    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(path, "cannot read camera JSON", expected="Open3D PinholeCameraIntrinsic JSON",
                         got=f"{type(err).__name__}: {err}") from None
    m = d.get("intrinsic_matrix") if isinstance(d, dict) else None
    if not isinstance(m, list) or len(m) != 9 or not all(isinstance(v, (int, float)) for v in m):
        raise InputError(path, "bad intrinsic_matrix", field="intrinsic_matrix",
                         expected="9 numbers (column-major 3x3)", got=clip_token(repr(m), 80))
    return _check_intrinsics(Intrinsics(float(m[0]), float(m[4]), float(m[6]), float(m[7])), path)


def _check_intrinsics(K: Intrinsics, source: str | Path) -> Intrinsics:
    vals = np.array(K, dtype=np.float64)
    if not np.all(np.isfinite(vals)) or K.fx <= 0 or K.fy <= 0:
        raise InputError(source, "invalid intrinsics", expected="finite fx, fy > 0", got=list(K))
    return Intrinsics(*(float(v) for v in vals))


def _open_image(path: Path):
    from PIL import Image, UnidentifiedImageError

    try:
        im = Image.open(path)
        im.load()
    except (UnidentifiedImageError, OSError, ValueError) as err:
        raise InputError(path, "cannot read image", expected="a PNG/JPEG image",
                         got=f"{type(err).__name__}: {err}") from None
    return im


def read_depth_png(path: str | Path) -> np.ndarray:
    """A 16-bit depth PNG as its raw integer values (H, W) (``uint16``; units set by the depth scale)."""
    path = Path(path)
    im = _open_image(path)
    if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise InputError(path, "depth image is not 16-bit", expected="a 16-bit grayscale PNG (mode I;16)",
                         got=f"mode {im.mode}")
    a = np.asarray(im)
    if a.ndim != 2:
        raise InputError(path, "depth image is not single-channel", expected="(H, W)", got=str(a.shape))
    if a.dtype != np.uint16:
        if a.size and (a.min() < 0 or a.max() > 65535):
            raise InputError(path, "depth values out of the 16-bit range", expected="0..65535",
                             got=f"[{a.min()}, {a.max()}]")
        a = a.astype(np.uint16)
    return a


def read_color(path: str | Path) -> np.ndarray:
    """A color image as (H, W, 3) ``uint8`` RGB (grey, palette or RGBA images are converted)."""
    path = Path(path)
    im = _open_image(path)
    if im.mode != "RGB":
        if im.mode.startswith("I") or im.mode == "F":
            raise InputError(path, "color image is not 8-bit", expected="an 8-bit RGB PNG/JPEG",
                             got=f"mode {im.mode}")
        im = im.convert("RGB")
    return np.asarray(im)


# ------------------------------------------------------------------------------- the sequence
@dataclass
class RGBDSequence:
    """One folder of RGB-D frames with intrinsics and camera-to-world poses.

    Build it with :meth:`detect`. ``frames`` lists the ids that have a color image, a depth image and a
    pose; frames missing one of them are left out with a note in ``warnings``.

    Attributes:
        folder: the folder holding the images (for 7-Scenes, the ``frames/`` folder).
        layout: one of :data:`LAYOUTS`.
        frames: sorted frame ids.
        intrinsics: (fx, fy, cx, cy) in pixels.
        name: label used for cloud and pair names (``7scenes_redkitchen``, ``icl_lr1``).
        dataset, gt_kind: provenance strings written into pair meta.
        depth_scale: raw depth units per metre (1000: millimetres).
        extra_meta: layout-specific meta for pairs (``{"depth": "noisy"}``, ...).
    """

    folder: Path
    layout: str
    frames: list[int]
    intrinsics: Intrinsics
    color_paths: dict[int, Path] = field(repr=False)
    depth_paths: dict[int, Path] = field(repr=False)
    name: str = ""
    dataset: str = ""
    gt_kind: str = ""
    depth_scale: float = DEPTH_SCALE
    extra_meta: dict[str, Any] = field(default_factory=dict)
    pair_suffix: str = ""
    warnings: list[str] = field(default_factory=list, repr=False)
    pose_paths: dict[int, Path] = field(default_factory=dict, repr=False)
    _poses: dict[int, np.ndarray] = field(default_factory=dict, repr=False)

    # -- construction
    @classmethod
    def detect(cls, folder: str | Path) -> RGBDSequence:
        """Recognise the layout of ``folder`` (see the module docstring) and index its frames.

        Raises:
            InputError: the folder does not exist, matches no known layout (the message lists what was
                looked for and what is there), has no complete frame, or has unreadable intrinsics/poses.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise InputError(folder, "RGB-D folder not found", expected="a folder of RGB-D frames",
                             got="a file" if folder.exists() else "no such folder")
        frames_dir = folder / "frames"
        if frames_dir.is_dir() and any(_7S_DEPTH.match(p.name) for p in frames_dir.iterdir()):
            return cls._seven_scenes(frames_dir)
        if any(_7S_DEPTH.match(p.name) for p in folder.iterdir()):
            return cls._seven_scenes(folder)
        if (folder / "depth").is_dir():
            if (folder / "trajectory.log").is_file() and (folder / "color").is_dir():
                return cls._icl(folder, ICL_NOISY, folder / "color", folder / "trajectory.log")
            if (folder / "trajectory_open3d_pipeline.log").is_file() and (folder / "image").is_dir():
                return cls._icl(folder, ICL_CLEAN_MICRO, folder / "image", folder / "trajectory_open3d_pipeline.log")
        found = sorted(p.name + ("/" if p.is_dir() else "") for p in folder.iterdir())
        raise InputError(folder, "unknown RGB-D folder layout",
                         expected="7-Scenes frame-XXXXXX.{color.png|jpg,depth.png,pose.txt} (or frames/), "
                         "ICL-NUIM color/ + depth/ + trajectory.log, or image/ + depth/ + "
                         "trajectory_open3d_pipeline.log",
                         got=(", ".join(found[:12]) + (" ..." if len(found) > 12 else "")) or "an empty folder")

    @classmethod
    def _seven_scenes(cls, frames_dir: Path) -> RGBDSequence:
        root = frames_dir.parent if frames_dir.name == "frames" else frames_dir
        warn: list[str] = []
        color, depth, poses = {}, {}, {}
        for p in frames_dir.iterdir():
            m = _7S_DEPTH.match(p.name)
            if not m:
                continue
            i = int(m.group(1))
            stem = p.name[: -len(".depth.png")]
            c = next((frames_dir / f"{stem}.color.{ext}" for ext in ("png", "jpg", "jpeg")
                      if (frames_dir / f"{stem}.color.{ext}").is_file()), None)
            pose = frames_dir / f"{stem}.pose.txt"
            if c is None or not pose.is_file():
                warn.append(f"frame {i}: no {'color image' if c is None else 'pose.txt'}; left out")
                continue
            color[i], depth[i], poses[i] = c, p, pose
        K_path = next((d / "camera-intrinsics.txt" for d in (frames_dir, frames_dir.parent)
                       if (d / "camera-intrinsics.txt").is_file()), None)
        if K_path is not None:
            K = read_intrinsics_txt(K_path)
        else:
            K = SEVEN_SCENES_DEFAULT
            warn.append(f"no camera-intrinsics.txt; using the 7-Scenes intrinsics {list(K)}")
        name = root.name
        scene = name[len("7scenes_"):] if name.startswith("7scenes_") else name
        dataset = f"Microsoft 7-Scenes {scene}"
        if scene == "redkitchen":
            dataset += " (via andyzeng/tsdf-fusion-python, tsdf-fusion, 3dmatch-toolbox)"
        return cls._from_frames(frames_dir, SEVEN_SCENES, color, depth, K, name=name, dataset=dataset,
                           warn=warn, pose_paths=poses)

    @classmethod
    def _icl(cls, folder: Path, layout: str, color_dir: Path, traj: Path) -> RGBDSequence:
        warn: list[str] = []

        def index(d: Path, exts: tuple[str, ...]) -> dict[int, Path]:
            out: dict[int, Path] = {}
            for p in sorted(d.iterdir()):
                if p.suffix.lower() in exts and _NUM_STEM.match(p.stem):
                    i = int(p.stem)
                    if i not in out:  # first by sorted name: .jpg before .png
                        out[i] = p
            return out

        color = index(color_dir, (".jpg", ".jpeg", ".png"))
        depth = index(folder / "depth", (".png",))
        poses = read_trajectory_log(traj)
        for i in sorted(set(color) | set(depth)):
            if i not in color or i not in depth or i not in poses:
                what = "color image" if i not in color else "depth image" if i not in depth else f"pose in {traj.name}"
                warn.append(f"frame {i}: no {what}; left out")
                color.pop(i, None)
                depth.pop(i, None)
        cam = folder / "camera_primesense.json"
        K = read_intrinsics_json(cam) if cam.is_file() else PRIMESENSE
        return cls._from_frames(
            folder, layout, color, depth, K, name="icl_lr1", dataset=_DATASET[layout], warn=warn,
            poses={i: poses[i] for i in color},
            extra={"depth": "noisy" if layout == ICL_NOISY else "clean"},
            suffix="_noisy" if layout == ICL_NOISY else "_clean_pseudogt",
        )

    @classmethod
    def _from_frames(cls, folder, layout, color, depth, K, *, name, dataset, warn, pose_paths=None, poses=None,
                     extra=None, suffix="") -> RGBDSequence:
        """The sequence of the frames found with both a color and a depth image (a layout reader's last step)."""
        frames = sorted(set(color) & set(depth))
        if not frames:
            raise InputError(folder, f"no complete RGB-D frame ({layout} layout)",
                             expected="frames with color, depth and a pose", got="; ".join(warn[:3]) or "none")
        return cls(folder=folder, layout=layout, frames=frames, intrinsics=K,
                   color_paths={i: color[i] for i in frames}, depth_paths={i: depth[i] for i in frames},
                   name=name, dataset=dataset, gt_kind=_GT_KIND[layout], extra_meta=dict(extra or {}),
                   pair_suffix=suffix, warnings=warn, pose_paths=dict(pose_paths or {}), _poses=dict(poses or {}))

    # -- access
    def _check_frame(self, i: int) -> int:
        i = int(i)
        if i not in self.color_paths:
            shown = ", ".join(map(str, self.frames[:12])) + (" ..." if len(self.frames) > 12 else "")
            raise InputError(self.folder, f"frame {i} is not in this sequence", field="frame",
                             expected=f"one of {shown}", got=i)
        return i

    def pose(self, i: int) -> np.ndarray:
        """Camera-to-world pose of frame ``i`` (4x4 float64)."""
        i = self._check_frame(i)
        if i not in self._poses:
            p = self.pose_paths[i]
            try:
                T = np.loadtxt(p, dtype=np.float64, ndmin=2)
            except (ValueError, OSError) as err:
                raise InputError(p, "cannot parse pose", expected="a 4x4 matrix of numbers",
                                 got=exception_line(err, 120)) from None
            self._poses[i] = _check_pose(T, p, "camera-to-world pose")
        return self._poses[i].copy()

    def depth_raw(self, i: int) -> np.ndarray:
        """Raw 16-bit depth of frame ``i`` (H, W) ``uint16``; 0 = invalid, units ``1 / depth_scale`` m."""
        return read_depth_png(self.depth_paths[self._check_frame(i)])

    def depth(self, i: int) -> np.ndarray:
        """Depth of frame ``i`` in metres, (H, W) float32 (0 = invalid)."""
        return (self.depth_raw(i).astype(np.float64) / self.depth_scale).astype(np.float32)

    def color(self, i: int) -> np.ndarray:
        """Color of frame ``i``, (H, W, 3) float32 in [0, 1] (``uint8 / 255``)."""
        return read_color(self.color_paths[self._check_frame(i)]).astype(np.float32) / np.float32(255.0)

    def color_format(self, i: int) -> str:
        return self.color_paths[self._check_frame(i)].suffix.lower().lstrip(".").replace("jpeg", "jpg")


# ------------------------------------------------------------------------------- clouds, pairs
def backproject(seq: RGBDSequence, i: int, depth_max: float = DEPTH_MAX,
                depth_min: float = DEPTH_MIN) -> tuple[np.ndarray, np.ndarray]:
    """All valid pixels of frame ``i`` (``depth_min < z < depth_max``) in its camera frame.

    Returns:
        (N, 3) float64 positions (depth ``uint16 / depth_scale`` in float64; OpenCV convention) and
        (N, 3) float32 colors of the same pixels.
    """
    raw = seq.depth_raw(i)
    rgb = seq.color(i)
    if rgb.shape[:2] != raw.shape:
        raise InputError(seq.color_paths[int(i)], "color and depth images differ in size",
                         expected=f"{raw.shape[1]}x{raw.shape[0]} (as the depth)", got=f"{rgb.shape[1]}x{rgb.shape[0]}")
    z_img = raw.astype(np.float64) / seq.depth_scale
    v, u = np.nonzero((z_img > depth_min) & (z_img < depth_max))
    z = z_img[v, u]
    fx, fy, cx, cy = seq.intrinsics
    xyz = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)
    return xyz, rgb[v, u]


def frame_cloud(seq: RGBDSequence, i: int, voxel: float | None = VOXEL, depth_max: float = DEPTH_MAX) -> PointCloud:
    """Frame ``i`` as a colored cloud in its own camera frame, voxel-averaged at ``voxel`` metres
    (Open3D; ``None`` or 0 keeps every pixel)."""
    xyz, rgb = backproject(seq, i, depth_max)
    if len(xyz) == 0:
        raise InputError(seq.depth_paths[int(i)], "no valid depth pixels",
                         expected=f"depth in ({DEPTH_MIN}, {depth_max}) m", got="0 points")
    if voxel:
        xyz, rgb = voxel_downsample(xyz, rgb, voxel)
    return PointCloud(xyz, rgb, name=f"{seq.name}/frame-{int(i):06d}", sensor=np.eye(4))


def make_pair(seq: RGBDSequence, src_frame: int, tgt_frame: int, voxel: float | None = VOXEL,
              depth_max: float = DEPTH_MAX, overlap: bool = True) -> Pair:
    """A registration pair from two frames: clouds in their own camera frames and
    ``T_gt = inv(P_tgt) @ P_src``.

    ``meta`` mirrors the shared pairs (voxel_size, depth_max_m, intrinsics, depth_scale, frame, dataset,
    src_frame, tgt_frame, color or depth, gt_kind, has_rgb) and, with ``overlap``, adds ``overlap_src``,
    ``overlap_tgt`` (3DMatch convention on the full-resolution points, as the pair index csv) and
    ``overlap_bin`` (by the smaller side).
    """
    src_frame, tgt_frame = int(src_frame), int(tgt_frame)
    T = np.linalg.inv(seq.pose(tgt_frame)) @ seq.pose(src_frame)
    full = {}
    clouds = {}
    for side, f in (("src", src_frame), ("tgt", tgt_frame)):
        xyz, rgb = backproject(seq, f, depth_max)
        if len(xyz) == 0:
            raise InputError(seq.depth_paths[f], "no valid depth pixels",
                             expected=f"depth in ({DEPTH_MIN}, {depth_max}) m", got="0 points")
        full[side] = xyz
        if voxel:
            xyz, rgb = voxel_downsample(xyz, rgb, voxel)
        clouds[side] = PointCloud(xyz, rgb, name=f"{seq.name}/frame-{f:06d}", sensor=np.eye(4))
    meta: dict[str, Any] = {
        "voxel_size": voxel,
        "depth_max_m": depth_max,
        "intrinsics": list(seq.intrinsics),
        "depth_scale": seq.depth_scale,
        "frame": CAMERA_FRAME,
        "dataset": seq.dataset,
        "src_frame": src_frame,
        "tgt_frame": tgt_frame,
    }
    if seq.layout == SEVEN_SCENES:
        cs, ct = seq.color_format(src_frame), seq.color_format(tgt_frame)
        meta["color"] = cs if cs == ct else f"src {cs}, tgt {ct}"
    meta.update(seq.extra_meta)
    meta["gt_kind"] = seq.gt_kind
    meta["has_rgb"] = True
    if overlap:
        o_src, o_tgt = overlap_ratio(full["src"], full["tgt"], T)
        meta["overlap_src"] = o_src
        meta["overlap_tgt"] = o_tgt
        meta["overlap_bin"] = overlap_bin(min(o_src, o_tgt))
        meta["overlap_method"] = "3DMatch: full-res points voxelized at 2.5 cm, 3.75 cm radius under T_gt"
    name = f"{seq.name}_f{src_frame:04d}_f{tgt_frame:04d}{seq.pair_suffix}"
    return Pair(clouds["src"], clouds["tgt"], T, meta, name=name)


# ------------------------------------------------------------------------------- pair index csv
_INDEX_INT = ("src_frame", "tgt_frame")
_INDEX_FLOAT = ("rel_rot_deg", "rel_trans_m", "overlap_src", "overlap_tgt")


def read_pair_index(csv_path: str | Path) -> list[dict[str, Any]]:
    """Read ``pair_index_every20.csv`` (src_frame, tgt_frame, rel_rot_deg, rel_trans_m, overlap_src,
    overlap_tgt) into dicts, adding ``bin`` = :func:`overlap_bin` of the smaller overlap.

    Raises:
        InputError: missing columns (lists found and needed), or a value that is not a number (with its
            line number).
    """
    path = Path(csv_path)
    if not path.is_file():
        raise InputError(path, "pair index not found", expected="an existing .csv", got="no such file")
    rows: list[dict[str, Any]] = []
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        missing = [c for c in _INDEX_INT + _INDEX_FLOAT if c not in cols]
        if missing:
            raise InputError(path, f"missing columns {missing}", expected=list(_INDEX_INT + _INDEX_FLOAT),
                             got=list(cols))
        for r in reader:
            try:
                row: dict[str, Any] = {c: int(r[c]) for c in _INDEX_INT}
                row.update({c: float(r[c]) for c in _INDEX_FLOAT})
            except (TypeError, ValueError):
                raise InputError(path, f"line {reader.line_num}: bad value", expected="integer frames and "
                                 "numeric columns", got=repr({c: r.get(c) for c in _INDEX_INT + _INDEX_FLOAT})) from None
            row["bin"] = overlap_bin(min(row["overlap_src"], row["overlap_tgt"]))
            rows.append(row)
    return rows
