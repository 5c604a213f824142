"""Reading ``.xyzrgb`` / ``.txt`` clouds: 3 or 6 numeric columns per line, ``#`` comments.

A fast ``np.loadtxt`` pass, and on failure a slow pass that names the first offending line. Separate
because a text cloud has no header at all: its point count and columns come from the lines themselves,
and it needs neither Open3D nor numpy's file formats.
"""

from __future__ import annotations

import io
import re
import warnings as warnings_module
from pathlib import Path

import numpy as np

from gegs.errors import InputError
from gegs.io.arrays import _NO_COLOR_WARNING, _split_columns
from gegs.io.limits import _check_point_count

_TEXT_SPLIT = re.compile(r"[,\s]+")


def _count_data_lines(text: str) -> int:
    """Lines of a text cloud that hold a point (not blank, not only a ``#`` comment)."""
    return sum(1 for line in text.splitlines() if line.split("#", 1)[0].strip())


def _read_text(path: Path, source: str, max_points: int) -> tuple[np.ndarray, np.ndarray | None, list[str]]:
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(source, "not a text file (binary data)", expected="3 or 6 numeric columns per line",
                         got="undecodable bytes") from None
    if data.count(b"\n") >= max_points:  # cheap bound first; count precisely only when it may matter
        _check_point_count(source, _count_data_lines(text), max_points, "lines")
    try:
        with warnings_module.catch_warnings():
            warnings_module.simplefilter("ignore")  # "input contained no data" for comment-only files
            a = np.loadtxt(io.StringIO(text.replace(",", " ")), comments="#", dtype=np.float64, ndmin=2)
    except ValueError:
        a = None
    if a is None or a.shape[1] not in (3, 6):
        # Slow path: find the offending line and report it precisely.
        ncols = None
        for lineno, line in enumerate(text.splitlines(), start=1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            tok = [t for t in _TEXT_SPLIT.split(line) if t]
            try:
                [float(t) for t in tok]
            except ValueError:
                raise InputError(source, f"non-numeric value on line {lineno}", expected="numbers",
                                 got=repr(line[:60]), field=f"line {lineno}") from None
            if len(tok) not in (3, 6):
                raise InputError(source, f"wrong number of columns on line {lineno}",
                                 expected="3 (xyz) or 6 (xyz rgb)", got=len(tok), field=f"line {lineno}")
            if ncols is None:
                ncols = len(tok)
            elif len(tok) != ncols:
                raise InputError(source, f"inconsistent number of columns on line {lineno}",
                                 expected=ncols, got=len(tok), field=f"line {lineno}")
        if a is None:
            raise InputError(source, "cannot parse the text", expected="3 or 6 numeric columns per line")
    if a.size == 0:
        a = np.zeros((0, 3))
    xyz, rgb = _split_columns(a, source, "columns")
    warnings = [] if rgb is not None else [_NO_COLOR_WARNING]
    return xyz, rgb, warnings
