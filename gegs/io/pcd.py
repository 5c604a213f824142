"""Reading ``.pcd`` clouds: the header checked here (sizes, counts, body length), then read by Open3D.

Open3D returns an empty cloud for a truncated PCD, and a ``binary_compressed`` body inflates to what its
header declares, so both are checked against the header before Open3D reads the file. A module of its own
because the PCD header shares nothing with PLY's beyond the helpers in :mod:`gegs.io.open3d_formats`.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from gegs.errors import InputError
from gegs.io.arrays import _NO_COLOR_WARNING
from gegs.io.limits import MAX_POINTS_ENV, _check_point_count, _max_inflated_bytes, clip_token
from gegs.io.open3d_formats import _nonblank_lines, _o3d_read, _read_header_bytes


def _is_pcd_end(line: bytes) -> bool:
    r"""``DATA``, a blank, then anything but CR (one final CR allowed): what ``^DATA[ \t]+[^\r\n]*\r?\n``
    matched."""
    if line.endswith(b"\r"):
        line = line[:-1]
    return line.startswith((b"DATA ", b"DATA\t")) and b"\r" not in line


def _read_pcd(path: Path, source: str, max_points: int) -> tuple[np.ndarray, np.ndarray | None, list[str]]:
    warnings: list[str] = []
    raw, length = _read_header_bytes(path, source, _is_pcd_end, "PCD", "DATA")
    hdr: dict[str, list[str]] = {}
    for line in raw.decode("ascii", errors="replace").splitlines():
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        hdr[tok[0].upper()] = tok[1:]
    if "FIELDS" not in hdr:
        raise InputError(source, "not a valid PCD file: no FIELDS line", expected="a PCD header",
                         got=f"first bytes {raw[:24]!r}", field="FIELDS")
    fields = hdr["FIELDS"]
    nf = len(fields)

    def ints(key: str, default: list[int] | None = None) -> list[int]:
        if key not in hdr:
            if default is None:
                raise InputError(source, f"PCD header has no {key} line", field=key)
            return default
        try:
            return [int(v) for v in hdr[key]]
        except ValueError:
            raise InputError(source, f"non-integer {key} in PCD header", expected="integers",
                             got=clip_token(" ".join(hdr[key])), field=key) from None

    sizes = ints("SIZE")
    counts = ints("COUNT", [1] * nf)
    types = hdr.get("TYPE", [])
    for key, vals in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(vals) != nf:
            raise InputError(source, f"PCD header {key} does not match FIELDS", expected=f"{nf} values",
                             got=f"{len(vals)}", field=key)
    width = ints("WIDTH")
    height = ints("HEIGHT", [1])
    if len(width) != 1 or len(height) != 1:
        raise InputError(source, "bad WIDTH/HEIGHT in PCD header", expected="one integer each",
                         got=clip_token(f"WIDTH {width} HEIGHT {height}"), field="WIDTH")
    n = width[0] * height[0]
    points = ints("POINTS", [n])
    if len(points) != 1 or points[0] != n:
        raise InputError(source, "PCD header is inconsistent: POINTS differs from WIDTH*HEIGHT",
                         expected=f"{n} (= {width[0]} x {height[0]})",
                         got=clip_token(" ".join(map(str, points))), field="POINTS")
    missing = [c for c in ("x", "y", "z") if c not in fields]
    if missing:
        raise InputError(source, "PCD has no x/y/z fields", expected="fields x, y, z",
                         got=clip_token(" ".join(fields)), field="FIELDS")
    data = hdr.get("DATA", [""])[0].lower() if hdr.get("DATA") else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise InputError(source, "unknown PCD DATA kind", expected="ascii, binary or binary_compressed",
                         got=clip_token(data) or "nothing", field="DATA")
    row = sum(s * c for s, c in zip(sizes, counts, strict=True))
    _check_point_count(source, n, max_points, "POINTS")
    if data == "binary_compressed" and n * row > _max_inflated_bytes(max_points, 1):
        # the only PCD body that inflates (to n * row bytes); the others cannot hold more than the file
        raise InputError(source,
                         f"PCD header declares too much point data; raise {MAX_POINTS_ENV} to allow more",
                         expected=f"at most {_max_inflated_bytes(max_points, 1):,} bytes",
                         got=f"{n:,} points of {row:,} bytes", field="COUNT")
    with open(path, "rb") as f:
        f.seek(length)
        body = f.read()
    if data == "binary":
        need = n * row
        if len(body) < need:
            raise InputError(source, "file is truncated or its header lies: body too short for the declared points",
                             expected=f"{n} points ({need} bytes)", got=f"{len(body) // row if row else 0} points "
                             f"({len(body)} bytes)", field="POINTS")
    elif data == "ascii":
        k = len(_nonblank_lines(body))
        if k < n:
            raise InputError(source, "file is truncated or its header lies: fewer point lines than declared",
                             expected=f"{n} point lines", got=f"{k} lines", field="POINTS")
    else:
        if len(body) < 8:
            raise InputError(source, "file is truncated: no compressed data", expected="at least 8 bytes of data",
                             got=f"{len(body)} bytes", field="DATA")
        csize, usize = struct.unpack("<II", body[:8])
        if csize > len(body) - 8:
            raise InputError(source, "file is truncated: compressed data shorter than declared",
                             expected=f"{csize} bytes", got=f"{len(body) - 8} bytes", field="DATA")
        if usize != n * row:
            raise InputError(source, "PCD header lies: uncompressed size does not match POINTS",
                             expected=f"{n * row} bytes ({n} points)", got=f"{usize} bytes", field="POINTS")
    xyz, o3d_rgb = _o3d_read(path, "pcd")
    if xyz.shape[0] != n:
        raise InputError(source, "Open3D could not read all the points", expected=f"{n} points",
                         got=f"{xyz.shape[0]}", field="POINTS")
    has_color = "rgb" in fields or "rgba" in fields
    rgb = o3d_rgb if has_color and o3d_rgb is not None and o3d_rgb.shape[0] == n else None
    if rgb is None:
        warnings.append(_NO_COLOR_WARNING)
    return xyz, rgb, warnings
