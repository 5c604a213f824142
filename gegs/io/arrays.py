"""Checks on arrays that every reader shares, and the last step that builds the :class:`PointCloud`.

Once a reader has its positions and colors as arrays, the rules are the same whatever the format: numeric
dtype, (N, 3) or (N, 6) columns, colors scaled to [0, 1], NaN/Inf points dropped, the point count and
coordinate range checked (``_finish``). Keyed containers (``.npz`` archives, ``.pth`` dicts) pick their
arrays the same way (``_pick_arrays``). Kept apart from the format modules so that each format only
parses, and a rule changed here changes for all of them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gegs.errors import InputError
from gegs.io.limits import _check_point_count, check_coordinate_range, clip_token
from gegs.types import PointCloud, unit_colors

POSITION_KEYS: tuple[str, ...] = ("xyz", "points", "pos")
"""Keys looked up, in order, for positions in ``.npz`` archives and ``.pth`` dicts."""

COLOR_KEYS: tuple[str, ...] = ("rgb", "colors", "color")
"""Keys looked up, in order, for colors in ``.npz`` archives and ``.pth`` dicts."""

_NO_COLOR_WARNING = "no color in file: rgb is None (geometry-only cloud)"


def _check_numeric(a: np.ndarray, source: str, field_name: str) -> None:
    if a.dtype.kind not in "biuf":
        raise InputError(
            source,
            "array is not numeric",
            expected="an integer or float array",
            got=f"dtype {a.dtype}",
            field=field_name,
        )


def _split_columns(a: np.ndarray, source: str, field_name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Split an (N, 3) xyz or (N, 6) xyz+rgb array (the Color3DMatch layout)."""
    a = np.asarray(a)
    _check_numeric(a, source, field_name)
    if a.ndim != 2 or a.shape[1] not in (3, 6):
        raise InputError(
            source,
            "wrong array shape",
            expected="(N, 3) xyz or (N, 6) xyz+rgb",
            got=f"shape {tuple(a.shape)}",
            field=field_name,
        )
    if a.shape[1] == 6:
        return a[:, :3], a[:, 3:6]
    return a, None


def _normalize_colors(rgb: np.ndarray, source: str, warnings: list[str], field_name: str) -> np.ndarray:
    """Raw colors -> float32 in [0, 1] by the one color rule (:func:`gegs.types.unit_colors`: integers /
    255, floats in (1, 255] / 255 with a warning, negative or > 255 refused); a file's NaN/Inf colors
    become 0.5 grey with a warning."""
    if rgb.dtype.kind == "b":
        raise InputError(source, "colors are not numbers", expected="integer or float colors",
                         got=f"dtype {rgb.dtype}", field=field_name)
    return unit_colors(rgb, source, warnings, field=field_name, nonfinite="grey")


def _finish(
    source: str,
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    warnings: list[str],
    name: str,
    min_points: int,
    max_abs_coord: float,
    max_points: int,
    xyz_field: str = "xyz",
    rgb_field: str = "rgb",
) -> PointCloud:
    """The checks every format shares; builds the :class:`PointCloud`.

    The point cap is checked again on what was read: headers were checked before reading, but a ``.pth``
    has no header to check, and the copies made here are what costs memory.
    """
    xyz = np.asarray(xyz)
    _check_numeric(xyz, source, xyz_field)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(source, "wrong positions shape", expected="(N, 3)", got=f"shape {tuple(xyz.shape)}",
                         field=xyz_field)
    n_total = int(xyz.shape[0])
    _check_point_count(source, n_total, max_points, xyz_field)
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.ndim != 2 or rgb.shape[1] != 3 or rgb.shape[0] != n_total:
            raise InputError(
                source,
                "colors do not match the positions",
                expected=f"shape ({n_total}, 3) (one rgb per point)",
                got=f"shape {tuple(rgb.shape)}",
                field=rgb_field,
            )
    xyz64 = xyz.astype(np.float64, copy=False)
    finite = np.isfinite(xyz64).all(axis=1)
    n_bad = n_total - int(finite.sum())
    if n_bad:
        n_left = n_total - n_bad
        if n_left < min_points:
            raise InputError(
                source,
                f"too few valid points: {n_bad} of {n_total} points have NaN/Inf coordinates",
                expected=f"at least {min_points} finite points",
                got=n_left,
                field=xyz_field,
            )
        xyz64 = xyz64[finite]
        if rgb is not None:
            rgb = rgb[finite]
        warnings.append(f"dropped {n_bad} of {n_total} points with NaN/Inf coordinates")
    if xyz64.shape[0] < min_points:
        raise InputError(source, "too few points", expected=f"at least {min_points}", got=int(xyz64.shape[0]),
                         field=xyz_field)
    check_coordinate_range(xyz64, source, xyz_field, max_abs_coord)
    rgb_out = None if rgb is None else _normalize_colors(rgb, source, warnings, rgb_field)
    return PointCloud(xyz64.astype(np.float32), rgb_out, name, warnings)


def _pick_arrays(
    keys: list[str], get: Any, source: str, container: str
) -> tuple[np.ndarray, np.ndarray | None, str, str]:
    """Positions and optional colors from a key->array container (npz archive or dict)."""
    if "src_xyz" in keys and "tgt_xyz" in keys:
        raise InputError(source, "this is a pair file (src_xyz/tgt_xyz), not a single cloud: load it as a "
                         "pair with gegs.data.pairs.load_pair", expected="a single cloud", got="a pair file")
    pos_key = next((k for k in POSITION_KEYS if k in keys), None)
    col_key = next((k for k in COLOR_KEYS if k in keys), None)
    if pos_key is None and keys == ["arr_0"]:
        pos_key = "arr_0"
    if pos_key is None:
        raise InputError(
            source,
            f"no positions array in {container}",
            expected=f"a key {'/'.join(POSITION_KEYS)} (+ optional {'/'.join(COLOR_KEYS)})",
            got=clip_token(f"keys {sorted(keys)}"),
        )
    pos = np.asarray(get(pos_key))
    _check_numeric(pos, source, pos_key)
    rgb = None
    if col_key is not None:
        rgb = np.asarray(get(col_key))
        _check_numeric(rgb, source, col_key)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise InputError(source, "wrong positions shape", expected="(N, 3)", got=f"shape {tuple(pos.shape)}",
                             field=pos_key)
    else:
        pos, rgb = _split_columns(pos, source, pos_key)
    return pos, rgb, pos_key, col_key or pos_key
