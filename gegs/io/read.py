""":func:`read_cloud`: the one entry point for reading a cloud, dispatching on the file extension.

Checks what every file shares (exists, not a directory, known extension, not empty), hands the file to the
reader for its format, turns the parsers' exceptions into :class:`~gegs.errors.InputError`, and applies the
common rules (``_finish``). Separate from the format modules so that adding a format means one reader
module and a branch here.
"""

from __future__ import annotations

import pickle
import struct
import zipfile
import zlib
from pathlib import Path

from gegs.errors import InputError
from gegs.io.arrays import _finish
from gegs.io.limits import DEFAULT_MAX_ABS_COORD, DEFAULT_MIN_POINTS, _short, max_points_limit
from gegs.io.numpy_files import _read_npy, _read_npz
from gegs.io.pcd import _read_pcd
from gegs.io.ply import _read_ply
from gegs.io.text import _read_text
from gegs.io.torch_files import _read_pth
from gegs.types import PointCloud

SUPPORTED_EXTENSIONS: tuple[str, ...] = (".ply", ".pcd", ".npy", ".npz", ".xyzrgb", ".txt", ".pth")
"""File extensions :func:`read_cloud` understands (compared case-insensitively)."""


def read_cloud(
    path: str | Path,
    *,
    min_points: int = DEFAULT_MIN_POINTS,
    max_abs_coord: float = DEFAULT_MAX_ABS_COORD,
    name: str | None = None,
    max_points: int | None = None,
) -> PointCloud:
    """Read a point cloud (with colors when the file has them) and validate it.

    Formats (by extension, case-insensitive): ``.ply``/``.pcd`` (via Open3D, header checked first),
    ``.npy`` ((N, 3) or (N, 6) xyz+rgb, the Color3DMatch layout), ``.npz`` (keys ``xyz``/``points``/``pos``
    and optional ``rgb``/``colors``/``color``), ``.xyzrgb``/``.txt`` (3 or 6 columns, ``#`` comments,
    whitespace or commas), ``.pth`` (legacy or zip ``torch.save`` of an array, tensor or dict).

    Args:
        path: the file.
        min_points: refuse clouds with fewer valid (finite) points than this.
        max_abs_coord: refuse coordinates beyond this many metres from the origin.
        name: label for the cloud; defaults to the file name.
        max_points: refuse clouds of more points than this; default ``$GEGS_MAX_POINTS`` or
            :data:`DEFAULT_MAX_POINTS` (see :func:`max_points_limit`). Checked from the file's header
            before its body is read or inflated.

    Returns:
        A :class:`PointCloud` with float32 ``xyz``, float32 ``rgb`` in [0, 1] or None, and ``warnings``
        listing what was fixed on the way (dropped NaN points, missing color, rescaled colors, ...).

    Raises:
        InputError: for a missing, empty, unknown, truncated, lying, unsafe, oversized or implausible file.
        ConfigError: ``max_points`` or ``$GEGS_MAX_POINTS`` is not a positive whole number.
    """
    limit = max_points_limit(max_points)
    p = Path(path)
    source = str(path)
    if not p.exists():
        raise InputError(source, "file not found")
    if p.is_dir():
        raise InputError(source, "is a directory, not a file")
    ext = p.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise InputError(source, "unknown file extension", expected=f"one of {', '.join(SUPPORTED_EXTENSIONS)}",
                         got=repr(ext) if ext else "no extension")
    try:
        size = p.stat().st_size
    except OSError as e:
        raise InputError(source, f"cannot read file: {_short(e)}") from e
    if size == 0:
        raise InputError(source, "empty file (0 bytes)")
    pk, ck = "xyz", "rgb"
    try:
        if ext == ".ply":
            xyz, rgb, warnings = _read_ply(p, source, limit)
        elif ext == ".pcd":
            xyz, rgb, warnings = _read_pcd(p, source, limit)
        elif ext == ".npy":
            xyz, rgb, warnings = _read_npy(p, source, limit)
        elif ext == ".npz":
            xyz, rgb, warnings, pk, ck = _read_npz(p, source, limit)
        elif ext == ".pth":
            xyz, rgb, warnings, pk, ck = _read_pth(p, source, limit)
        else:
            xyz, rgb, warnings = _read_text(p, source, limit)
    except InputError:
        raise
    except MemoryError as e:
        raise InputError(source, f"cannot read {ext[1:]} file: out of memory (file too large or header lies)") from e
    except (ValueError, EOFError, pickle.UnpicklingError, OSError, zipfile.BadZipFile, KeyError, IndexError,
            TypeError, RuntimeError, struct.error, UnicodeDecodeError, AttributeError, ImportError,
            zlib.error, NotImplementedError) as e:
        raise InputError(source, f"cannot read {ext[1:]} file: {_short(e)}") from e
    return _finish(source, xyz, rgb, warnings, name if name is not None else p.name, min_points, max_abs_coord,
                   limit, xyz_field=pk, rgb_field=ck)
