"""Reading ``.npy`` and ``.npz`` clouds, with their sizes judged from headers before any data is read.

``np.load`` allocates what a header claims and inflates what an archive holds, so the point cap and the
body and inflated sizes are checked from the ``.npy`` header (:func:`read_npy_header`) and the zip directory
(:func:`check_npz_sizes`) first. Separate from the other formats because those header checks are also used
on their own: by :mod:`gegs.data.pairs` for pair archives and by :func:`~gegs.io.read_transform` for
``.npy`` transforms.
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from gegs.errors import InputError
from gegs.io.arrays import _NO_COLOR_WARNING, _pick_arrays, _split_columns
from gegs.io.limits import _check_inflated_total, _check_point_count, clip_token


def read_npy_header(fp: Any, source: str, field_name: str) -> tuple[tuple[int, ...], np.dtype, int]:
    """Shape, dtype and data offset of the ``.npy`` stream ``fp``, reading its header only (numpy caps the
    header at 10,000 bytes), so that sizes can be judged before any data is read or inflated."""
    fmt = np.lib.format
    version = fmt.read_magic(fp)
    if version == (1, 0):
        shape, _, dtype = fmt.read_array_header_1_0(fp)
    elif version == (2, 0):
        shape, _, dtype = fmt.read_array_header_2_0(fp)
    else:
        raise InputError(source, "unsupported .npy format version", expected="1.0 or 2.0",
                         got=f"{version[0]}.{version[1]}", field=clip_token(field_name))
    return tuple(shape), dtype, fp.tell()


def _check_npy_rows(source: str, shape: tuple[int, ...], max_points: int, field_name: str) -> None:
    """The point cap on a 2-D array (one point per row) as its header declares it. Other shapes are
    refused later by the shape checks; their memory is bounded by the file (or archive) size caps."""
    if len(shape) == 2:
        _check_point_count(source, shape[0], max_points, field_name)


def _npy_data_bytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    """Bytes of array data a ``.npy`` header implies (exact Python ints: no overflow on crafted shapes)."""
    return math.prod(shape) * dtype.itemsize


def check_npz_sizes(path: str | Path, source: str, *, max_points: int, clouds: int = 1) -> None:
    """Refuse an ``.npz`` archive that would inflate beyond what ``clouds`` clouds of ``max_points`` points
    need, reading only the zip directory and each ``.npy`` member's header.

    ``np.savez_compressed`` of 25M zero points is a 290 KB file that ``np.load`` inflates to 300 MB (and the
    float64 copies downstream to 1.7 GB), so the upload size says nothing about memory. Each member's header
    gives its shape (rows are points, capped) and its declared zip size must equal what the header implies:
    ``zipfile`` never yields more than the declared size, so an agreeing pair bounds what ``np.load``
    allocates, and a disagreeing one is a crafted or corrupt file. Last, the declared sizes of all members
    together are capped (members never read still cost nothing, but nothing that big is a cloud file).
    Object (pickled) members are left to ``np.load``, which refuses them.

    Raises:
        InputError: a refusal, naming the member as the field. Corrupt archives raise what ``zipfile``,
            ``zlib`` or ``numpy`` raise; callers wrap those.
    """
    with zipfile.ZipFile(path) as zf:
        infos = [i for i in zf.infolist() if not i.is_dir()]
        for info in infos:
            if not info.filename.endswith(".npy"):
                continue
            key = info.filename[: -len(".npy")]
            with zf.open(info) as member:
                shape, dtype, offset = read_npy_header(member, source, key)
            _check_npy_rows(source, shape, max_points, key)
            if dtype.hasobject:
                continue
            implied = offset + _npy_data_bytes(shape, dtype)
            if implied != info.file_size:
                raise InputError(
                    source,
                    "archive member size does not match its .npy header (corrupt or crafted file)",
                    expected=f"{implied:,} bytes for shape {clip_token(shape)} {clip_token(dtype)}",
                    got=f"{info.file_size:,} bytes declared",
                    field=clip_token(key),
                )
        _check_inflated_total(source, sum(i.file_size for i in infos), max_points, clouds, "archive")


def _np_load(path: Path, source: str, what: str) -> Any:
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as e:
        if "pickle" in str(e):
            raise InputError(source, "refusing a pickled (object) array: only numeric arrays can be loaded",
                             expected=f"a numeric {what}", got="pickled data") from e
        raise


def _check_npy_file(path: Path, source: str, max_points: int) -> None:
    """The point cap, and a body long enough for the header's shape, from a plain ``.npy`` header alone
    (``np.load`` would first allocate what the header claims)."""
    with open(path, "rb") as f:
        shape, dtype, offset = read_npy_header(f, source, "array")
    _check_npy_rows(source, shape, max_points, "array")
    if dtype.hasobject:
        return  # pickled: np.load refuses it with its own message
    need = _npy_data_bytes(shape, dtype)
    have = path.stat().st_size - offset
    if have < need:
        raise InputError(source,
                         "file is truncated or its header lies: body too short for the declared array",
                         expected=f"{need:,} bytes of data for shape {clip_token(shape)} {clip_token(dtype)}",
                         got=f"{have:,} bytes", field="array")


def _read_npy(path: Path, source: str, max_points: int) -> tuple[np.ndarray, np.ndarray | None, list[str]]:
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic != b"\x93NUMPY":
        raise InputError(source, "not a .npy file (bad magic)", expected="b'\\x93NUMPY'", got=repr(magic))
    _check_npy_file(path, source, max_points)
    a = _np_load(path, source, "(N, 3) or (N, 6) array")
    xyz, rgb = _split_columns(a, source, "array")
    warnings = [] if rgb is not None else [_NO_COLOR_WARNING]
    return xyz, rgb, warnings


def _read_npz(
    path: Path, source: str, max_points: int
) -> tuple[np.ndarray, np.ndarray | None, list[str], str, str]:
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            first = f.read(8)
        raise InputError(source, "not a .npz (zip) archive", expected="a numpy.savez archive",
                         got=f"first bytes {first!r}")
    check_npz_sizes(path, source, max_points=max_points, clouds=1)
    with _np_load(path, source, "archive") as z:
        keys = list(z.files)

        def get(k: str) -> np.ndarray:
            try:
                return z[k]
            except ValueError as e:
                if "pickle" in str(e):
                    raise InputError(source, "refusing a pickled (object) array", expected="a numeric array",
                                     got="pickled data", field=k) from e
                raise

        xyz, rgb, pk, ck = _pick_arrays(keys, get, source, "npz archive")
    warnings = [] if rgb is not None else [_NO_COLOR_WARNING]
    return xyz, rgb, warnings, pk, ck
