"""The uniform ``.npz`` pair format of ``shared/data/pairs`` (read, validate, write).

One ``numpy.savez_compressed`` archive per pair, readable with ``np.load`` without ``allow_pickle``:

============  ====================  ==========================================================
key           shape / dtype         meaning
============  ====================  ==========================================================
``src_xyz``   (N, 3) float32        source points, metres
``src_rgb``   (N, 3) float32 [0,1]  source colors (constant 0.5 grey when ``meta.has_rgb`` is false)
``tgt_xyz``   (M, 3) float32        target points
``tgt_rgb``   (M, 3) float32 [0,1]  target colors
``T_gt``      (4, 4) float64        maps **source into the target frame** (optional: absent = unknown)
``meta``      0-d str (JSON)        provenance: dataset, frame ids, voxel size, ``gt_kind``, ``has_rgb``
============  ====================  ==========================================================

Reading is lenient where a reader can be (integer positions, ``uint8`` colors, missing ``*_rgb`` or
``meta``, non-finite rows are dropped with a counted warning) and strict where guessing would be wrong
(shapes, lengths, colors outside [0, 1], coordinates beyond ``DEFAULT_MAX_ABS_COORD`` metres, a ``T_gt``
that is not rigid): those raise :class:`~gegs.errors.InputError` naming the file, the key, what was
expected and what was found. Pair files are uploads too, so they get :func:`gegs.io.read_cloud`'s
guards: a point cap per cloud checked from each member's ``.npy`` header before anything is inflated
(:func:`gegs.io.check_npz_sizes`), and bounded echoes of what the file holds.
"""

from __future__ import annotations

import json
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from gegs.errors import InputError, clip_token
from gegs.files import atomic_write
from gegs.geometry.se3 import RIGID_EXPECTED, rigid_problem
from gegs.io import (
    DEFAULT_MAX_ABS_COORD,
    check_coordinate_range,
    check_npz_sizes,
    max_points_limit,
    read_npy_header,
)
from gegs.types import CAMERA_FRAME, Pair, PointCloud, unit_colors

REQUIRED_KEYS = ("src_xyz", "tgt_xyz")
"""Keys a pair file must have; ``src_rgb``/``tgt_rgb``, ``T_gt`` and ``meta`` are optional on read."""
ALL_KEYS = ("src_xyz", "src_rgb", "tgt_xyz", "tgt_rgb", "T_gt", "meta")
MIN_POINTS = 16
"""Fewest points a cloud may keep after dropping non-finite rows."""
RIGID_TOL = 1e-3
"""Tolerance on ``R^T R = I``, ``det R = 1`` and the last row for ``T_gt`` (files print ~8 digits)."""
GREY = 0.5


def _warn(cloud_warnings: list[str] | None, msg: str) -> None:
    if cloud_warnings is not None:
        cloud_warnings.append(msg)
    warnings.warn(msg, UserWarning, stacklevel=4)


def validate_cloud_arrays(
    xyz: Any,
    rgb: Any | None,
    source: str | Path,
    *,
    xyz_field: str = "xyz",
    rgb_field: str = "rgb",
    name: str = "",
    min_points: int = MIN_POINTS,
    max_abs_coord: float = DEFAULT_MAX_ABS_COORD,
) -> PointCloud:
    """Check and normalise one cloud's arrays into a :class:`PointCloud`.

    ``xyz`` must be a real (N, 3) array (cast to float32). ``rgb`` (or None) must be (N, 3), read by the
    one color rule every input follows (:data:`gegs.types.COLOR_RULE`: integers and floats above 1 are
    0-255, floats otherwise [0, 1]; what ``read_cloud`` and ``gegs.register`` do). Rows whose position or color is
    NaN/Inf are dropped and counted in ``PointCloud.warnings`` (and a :class:`UserWarning`); fewer than
    ``min_points`` left is an error, and so is a coordinate beyond ``max_abs_coord`` metres (the check
    :func:`gegs.io.read_cloud` applies, made on the values as given, before the float32 cast could turn
    a huge float64 into an Inf that would be dropped as if it were a NaN).

    Raises:
        InputError: wrong shape or dtype, xyz/rgb length mismatch, colors out of range, too few points,
            coordinates out of range.
    """
    src = str(source)
    xyz = np.asarray(xyz)
    if xyz.dtype.kind not in "fiu":
        raise InputError(src, "positions must be real numbers", field=xyz_field,
                         expected="float32 (N, 3)", got=f"dtype {xyz.dtype}")
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(src, "positions have the wrong shape", field=xyz_field,
                         expected="(N, 3)", got=str(tuple(xyz.shape)))
    cloud_warnings: list[str] = []
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.ndim != 2 or rgb.shape[1] != 3:
            raise InputError(src, "colors have the wrong shape", field=rgb_field,
                             expected="(N, 3)", got=str(tuple(rgb.shape)))
        if rgb.shape[0] != xyz.shape[0]:
            raise InputError(src, f"{xyz_field} and {rgb_field} have different lengths", field=rgb_field,
                             expected=f"{xyz.shape[0]} rows (as {xyz_field})", got=f"{rgb.shape[0]} rows")
        if rgb.dtype.kind not in "iuf":
            raise InputError(src, "colors are not numbers", field=rgb_field,
                             expected="floats in [0, 1], or 0-255 (uint8 or floats above 1)", got=f"dtype {rgb.dtype}")
    finite = np.isfinite(xyz).all(axis=1)
    if rgb is not None:
        finite &= np.isfinite(rgb).all(axis=1)
    n_bad = int(xyz.shape[0] - np.count_nonzero(finite))
    if n_bad:
        xyz = xyz[finite]
        rgb = rgb[finite] if rgb is not None else None
        where = xyz_field if rgb is None else f"{xyz_field}/{rgb_field}"
        _warn(cloud_warnings, f"{src} [{where}]: dropped {n_bad} of {n_bad + xyz.shape[0]} points "
                              "with NaN/Inf values")
    if xyz.shape[0] < min_points:
        raise InputError(src, "too few valid points", field=xyz_field,
                         expected=f">= {min_points} finite points", got=xyz.shape[0])
    check_coordinate_range(xyz, src, xyz_field, max_abs_coord)
    xyz = xyz.astype(np.float32, copy=False)
    if rgb is not None:  # the one color rule every way colors enter follows (gegs.types.COLOR_RULE)
        rgb = unit_colors(rgb, src, cloud_warnings, field=rgb_field)
    return PointCloud(xyz, rgb, name=name, warnings=cloud_warnings)


def validate_transform(T: Any, source: str | Path, field: str = "T_gt", tol: float = RIGID_TOL) -> np.ndarray:
    """A finite rigid 4x4 as float64, or :class:`InputError` (``se3.rigid_problem`` with ``tol``)."""
    T = np.asarray(T)
    if T.dtype.kind not in "fiu":
        raise InputError(source, "transform must be real numbers", field=field,
                         expected="float64 (4, 4)", got=f"dtype {T.dtype}")
    if T.shape != (4, 4):
        raise InputError(source, "transform has the wrong shape", field=field,
                         expected="(4, 4)", got=str(tuple(T.shape)))
    T = T.astype(np.float64)
    if not np.all(np.isfinite(T)):
        raise InputError(source, "transform has NaN/Inf entries", field=field,
                         expected="a finite rigid 4x4", got="non-finite values")
    problem = rigid_problem(T, tol)
    if problem is not None:
        raise InputError(source, "transform is not rigid", field=field, expected=f"{RIGID_EXPECTED} (tol {tol:g})",
                         got=problem)
    return T


def _parse_meta(raw: np.ndarray, source: str) -> dict[str, Any]:
    if raw.shape != () or raw.dtype.kind not in "US":
        warnings.warn(f"{source} [meta]: expected a 0-d str of JSON, got dtype {raw.dtype} shape "
                      f"{raw.shape}; kept as meta['raw']", UserWarning, stacklevel=3)
        return {"raw": str(raw.tolist())}
    text = raw.item()
    if isinstance(text, bytes):
        text = text.decode("utf-8", errors="replace")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as err:
        warnings.warn(f"{source} [meta]: not JSON ({err.msg} at char {err.pos}); kept as meta['raw']",
                      UserWarning, stacklevel=3)
        return {"raw": text}
    if not isinstance(meta, dict):
        warnings.warn(f"{source} [meta]: JSON is a {type(meta).__name__}, not an object; kept as meta['raw']",
                      UserWarning, stacklevel=3)
        return {"raw": text}
    return meta


_READ_ERRORS = (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, zlib.error, NotImplementedError,
                RuntimeError)
"""What numpy, zipfile and zlib raise on a corrupt or unsupported archive."""


def _refuse_single_npy(path: Path, src: str) -> None:
    """A lone ``.npy`` saved under an ``.npz`` name: refused from its header, before ``np.load`` would
    read the whole array only to find it is not an archive."""
    with open(path, "rb") as f:
        if f.read(6) != b"\x93NUMPY":
            return
        f.seek(0)
        try:
            shape: object = read_npy_header(f, src, "array")[0]
        except (InputError, *_READ_ERRORS):
            shape = "?"
    raise InputError(src, "not an npz archive", expected="a numpy .npz (zip) file",
                     got=f"a single .npy array of shape {clip_token(shape)}")


def load_pair(path: str | Path, *, max_points: int | None = None) -> Pair:
    """Read one pair ``.npz`` into a :class:`Pair` (name = file stem, ``meta`` parsed from JSON).

    Colors are dropped (``rgb = None``) when ``meta["has_rgb"]`` is false (the ``nocolor_*`` files keep a
    constant 0.5 grey there), and when a ``*_rgb`` key is absent (with a warning).

    Args:
        path: the pair file.
        max_points: most points per cloud; default ``$GEGS_MAX_POINTS`` or ``DEFAULT_MAX_POINTS``
            (:func:`gegs.io.max_points_limit`). Checked from the members' headers before inflating them.

    Raises:
        InputError: not an npz archive, missing keys (the message lists found and needed keys), wrong
            shapes/dtypes, xyz/rgb length mismatch, colors out of [0, 1], fewer than 16 finite points,
            coordinates beyond ``DEFAULT_MAX_ABS_COORD`` metres, a cloud over the point cap, an archive
            whose members' declared sizes disagree with their headers or exceed the cap, or a ``T_gt``
            that is not a finite rigid 4x4 (tolerance 1e-3).
        ConfigError: ``max_points`` or ``$GEGS_MAX_POINTS`` is not a positive whole number.
    """
    limit = max_points_limit(max_points)
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise InputError(src, "pair file not found", expected="an existing .npz file",
                         got="a directory" if path.is_dir() else "no such file")
    _refuse_single_npy(path, src)
    if zipfile.is_zipfile(path):
        try:
            check_npz_sizes(path, src, max_points=limit, clouds=2)
        except _READ_ERRORS as err:
            raise InputError(src, "not a readable npz archive", expected="a numpy .npz (zip) file",
                             got=clip_token(f"{type(err).__name__}: {err}", 200)) from None
    try:
        npz = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as err:
        raise InputError(src, "not a readable npz archive", expected="a numpy .npz (zip) file",
                         got=clip_token(f"{type(err).__name__}: {err}", 200)) from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise InputError(src, "not an npz archive", expected="a numpy .npz (zip) file",
                         got=f"a single .npy array of shape {getattr(npz, 'shape', '?')}")
    with npz:
        found = sorted(npz.files)
        missing = [k for k in REQUIRED_KEYS if k not in found]
        if missing:
            raise InputError(src, f"missing keys {missing}", expected=f"keys {list(ALL_KEYS)} "
                             f"(required: {list(REQUIRED_KEYS)})", got=clip_token(f"keys {found}", 120))
        try:
            arrays = {k: npz[k] for k in ALL_KEYS if k in found}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as err:
            # object arrays (would need pickle) or a truncated/corrupt member
            raise InputError(src, "an array in the archive cannot be read", expected="plain numeric arrays "
                             "(np.load without allow_pickle)",
                             got=clip_token(f"{type(err).__name__}: {err}", 200)) from None

    meta = _parse_meta(arrays["meta"], src) if "meta" in arrays else {}
    has_rgb = meta.get("has_rgb", True) is not False
    clouds = {}
    for side in ("src", "tgt"):
        rgb = arrays.get(f"{side}_rgb")
        if rgb is None and has_rgb:
            warnings.warn(f"{src}: no '{side}_rgb' key; {side} cloud loaded without color", UserWarning,
                          stacklevel=2)
        cloud = validate_cloud_arrays(arrays[f"{side}_xyz"], rgb, src, xyz_field=f"{side}_xyz",
                                      rgb_field=f"{side}_rgb", name=f"{path.stem}:{side}")
        if not has_rgb:
            cloud.rgb = None
        cloud.sensor = _sensor(meta, side, src)
        clouds[side] = cloud
    T = validate_transform(arrays["T_gt"], src) if "T_gt" in arrays else None
    return Pair(clouds["src"], clouds["tgt"], T, meta, name=path.stem)


def _sensor(meta: dict[str, Any], side: str, source: str) -> np.ndarray | None:
    """The cloud's ``sensor`` (:class:`~gegs.types.PointCloud`) from the pair's meta: the identity when
    ``meta["frame"]`` says the clouds are scans in their cameras' frames (:data:`~gegs.types.CAMERA_FRAME`),
    ``meta["sensors"][side]`` (a rigid 4x4) where :func:`save_pair` wrote one, else None (unknown)."""
    sensors = meta.get("sensors")
    given = sensors.get(side) if isinstance(sensors, dict) else None
    if given is not None:
        try:
            return validate_transform(np.asarray(given, dtype=np.float64), source, field=f"meta.sensors.{side}")
        except (TypeError, ValueError):
            raise InputError(source, "a sensor pose is not a 4x4 of numbers", field=f"meta.sensors.{side}",
                             expected="a rigid 4x4", got=clip_token(repr(given), 80)) from None
    return np.eye(4) if meta.get("frame") == CAMERA_FRAME else None


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"meta value of type {type(o).__name__} is not JSON-serializable")


def save_pair(path: str | Path, pair: Pair) -> Path:
    """Write ``pair`` in the shared ``.npz`` format (``savez_compressed``) at exactly ``path``.

    A cloud without colors is stored as constant 0.5 grey and ``meta["has_rgb"]`` is set false (true
    when both clouds have colors); ``T_gt = None`` omits the key. ``meta`` is written as a 0-d str of
    JSON (numpy scalars/arrays converted). The file is written to a temporary name and renamed, so a
    failed write never leaves a half file. Returns the path written.

    Raises:
        InputError: a cloud with the wrong shapes, or a ``T_gt`` that is not a rigid 4x4.
    """
    path = Path(path)
    label = f"pair '{pair.name}'" if pair.name else "pair"
    arrays: dict[str, np.ndarray] = {}
    for side, cloud in (("src", pair.src), ("tgt", pair.tgt)):
        xyz = np.asarray(cloud.xyz)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise InputError(label, "positions have the wrong shape", field=f"{side}_xyz",
                             expected="(N, 3)", got=str(tuple(xyz.shape)))
        arrays[f"{side}_xyz"] = np.ascontiguousarray(xyz, dtype=np.float32)
        if cloud.rgb is None:
            arrays[f"{side}_rgb"] = np.full((xyz.shape[0], 3), GREY, dtype=np.float32)
        else:
            rgb = np.asarray(cloud.rgb)
            if rgb.shape != xyz.shape:
                raise InputError(label, "colors do not match positions", field=f"{side}_rgb",
                                 expected=str(tuple(xyz.shape)), got=str(tuple(rgb.shape)))
            arrays[f"{side}_rgb"] = np.ascontiguousarray(rgb, dtype=np.float32)
    if pair.T_gt is not None:
        arrays["T_gt"] = validate_transform(pair.T_gt, label)
    meta = dict(pair.meta)
    meta["has_rgb"] = bool(pair.src.rgb is not None and pair.tgt.rgb is not None)
    sensors = {side: c.sensor for side, c in (("src", pair.src), ("tgt", pair.tgt)) if c.sensor is not None}
    if len(sensors) == 2 and all(np.allclose(S, np.eye(4)) for S in sensors.values()):
        meta["frame"] = CAMERA_FRAME  # load_pair gives both the identity back
    elif sensors:
        meta["sensors"] = {side: np.asarray(S).tolist() for side, S in sensors.items()}
    try:
        arrays["meta"] = np.array(json.dumps(meta, default=_json_default))
    except (TypeError, ValueError) as err:
        raise InputError(label, "meta cannot be written as JSON", field="meta",
                         expected="JSON-serializable values", got=str(err)) from None

    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda f: np.savez_compressed(f, **arrays), mode=0o600)  # may hold a user's upload


def pair_summary(pair: Pair) -> dict[str, Any]:
    """A small JSON-friendly description: name, point counts, whether GT and colors are present, meta."""
    return {
        "name": pair.name,
        "n_src": len(pair.src),
        "n_tgt": len(pair.tgt),
        "has_gt": pair.has_gt,
        "has_rgb": bool(pair.src.rgb is not None and pair.tgt.rgb is not None),
        "meta": dict(pair.meta),
    }
