"""What the PLY and PCD readers share: a bounded header read, and the Open3D read that follows the checks.

Both formats start with a text header that the readers parse themselves before Open3D sees the file
(Open3D pads or empties what it cannot read, see :mod:`gegs.io`): the header bytes are read here, at most
:data:`~gegs.io.HEADER_LIMIT` of them, an ASCII body's non-blank lines are listed here, and the checked
file is handed to Open3D here. Kept apart so that :mod:`gegs.io.ply` and :mod:`gegs.io.pcd` do not depend
on each other.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gegs.errors import InputError
from gegs.io.limits import HEADER_LIMIT


def _o3d_read(path: Path, fmt: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Points and colors (float64, Open3D's /255 scaling) as Open3D reads them, warnings silenced."""
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pc = o3d.io.read_point_cloud(str(path), format=fmt, remove_nan_points=False,
                                     remove_infinite_points=False)
    xyz = np.asarray(pc.points, dtype=np.float64)
    rgb = np.asarray(pc.colors, dtype=np.float64) if pc.has_colors() else None
    return xyz, rgb


def _read_header_bytes(path: Path, source: str, is_end: Any, kind: str, end_name: str) -> tuple[bytes, int]:
    r"""The header bytes up to and including its end line (the first line, without its newline, for which
    ``is_end`` is true), and its length.

    Reads at most :data:`HEADER_LIMIT` bytes, never the whole file, and walks the lines with
    ``bytes.find``, so the cost is linear in the header whatever it holds (a regex such as
    ``^DATA[ \t]+[^\r\n]*\r?\n`` backtracks quadratically over a line of blanks without its newline:
    seconds for 30 KB, hours for 1 MB).
    """
    with open(path, "rb") as f:
        head = f.read(HEADER_LIMIT)
    start = 0
    while (nl := head.find(b"\n", start)) >= 0:
        if is_end(head[start:nl]):
            return head[: nl + 1], nl + 1
        start = nl + 1
    if len(head) >= HEADER_LIMIT:
        raise InputError(source,
                         f"{kind} header too large: no {end_name} line in the first {HEADER_LIMIT:,} bytes",
                         expected=f"a header of at most {HEADER_LIMIT:,} bytes", got="a longer header",
                         field="header")
    raise InputError(source, f"not a valid {kind} file: header end not found",
                     expected=f"a {kind} header", got=f"first bytes {head[:24]!r}", field="header")


def _nonblank_lines(body: bytes) -> list[tuple[int, bytes]]:
    """(1-based line number within the body, line) for each non-blank line."""
    return [(i + 1, ln) for i, ln in enumerate(body.splitlines()) if ln.strip()]
