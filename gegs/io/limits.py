"""Input limits, and the checks and message bounds built on them.

The caps every reader applies (fewest points, farthest coordinate, most points per cloud, largest header,
largest inflated archive) and the helpers that keep a message one bounded line (:func:`clip_token`,
``_short``). Separate because most modules of :mod:`gegs.io`, and :mod:`gegs.data.pairs` too, check
against the same numbers: one place to read or change them, importing nothing but numpy and
:mod:`gegs.errors`.
"""

from __future__ import annotations

import os

import numpy as np

from gegs.errors import ConfigError, InputError

DEFAULT_MIN_POINTS = 16
"""A cloud with fewer valid points than this is refused: nothing downstream can register it."""

DEFAULT_MAX_ABS_COORD = 1e4
"""Coordinates are metres; anything beyond 10 km from the origin is taken as a unit or format error."""

DEFAULT_MAX_POINTS = 5_000_000
"""Most points one cloud may have (unless ``$GEGS_MAX_POINTS`` or ``max_points`` says otherwise), meant to
let a 24 GB machine run the pipeline on a pair of such clouds; lower it where memory is tighter. It bounds
what a small upload can make the readers allocate (a 290 KB ``savez_compressed`` file of zeros inflates
to 25M points, and the readers' float64 copies of those to 1.7 GB)."""

MAX_POINTS_ENV = "GEGS_MAX_POINTS"
"""Environment variable that overrides ``DEFAULT_MAX_POINTS`` (read at each call)."""

HEADER_LIMIT = 64 * 1024
"""Most bytes a PLY/PCD header may take, end line included. Real headers are well under 1 KiB; the limit
keeps a file without its end line (or with a megabyte-long line) from being read or scanned whole."""

_ECHO_LIMIT = 60
"""Characters of a file-derived token quoted in a message (see :func:`clip_token`)."""

_BYTES_PER_POINT = 48
"""Uncompressed bytes per point allowed in an archive: float64 xyz + float64 rgb, the widest cloud arrays."""

_ARCHIVE_SLACK = 1 << 20
"""Uncompressed bytes allowed in an archive beyond its clouds: ``.npy`` headers, ``T_gt``, ``meta`` JSON."""


def clip_token(text: object, limit: int = _ECHO_LIMIT) -> str:
    """``text`` as it may be quoted in an error message: at most ``limit`` characters, then
    ``"... (N characters)"``.

    Tokens taken from a file (header keywords, property names, archive keys, pickle globals) can be any
    length; quoting a 900 KB one makes a 900 KB "one-line" message that clients, logs and the regexes run
    over messages downstream choke on. Every file-derived token put in a message goes through here.
    """
    s = str(text)
    if len(s) <= limit:
        return s
    return f"{s[:limit]}... ({len(s):,} characters)"


def max_points_limit(max_points: int | None = None) -> int:
    """The per-cloud point cap in force: ``max_points`` when given, else ``$GEGS_MAX_POINTS``, else
    :data:`DEFAULT_MAX_POINTS`.

    The environment is read at each call, not at import, so a server started with the variable (or a
    test that sets it) gets it. The variable may be written ``5000000``, ``5_000_000`` or ``5e6``.

    Raises:
        ConfigError: the argument or the variable is not a positive whole number.
    """
    if max_points is not None:
        value: object = max_points
        origin = "max_points"
    else:
        raw = os.environ.get(MAX_POINTS_ENV, "").strip()
        if not raw:
            return DEFAULT_MAX_POINTS
        origin = MAX_POINTS_ENV
        try:
            value = int(raw)
        except ValueError:
            try:
                f = float(raw)
                value = int(f) if f.is_integer() else raw
            except (ValueError, OverflowError):
                value = raw
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigError(f"{origin} must be a positive whole number of points, "
                          f"got {clip_token(repr(value))}")
    return int(value)


def _check_point_count(source: str, n: int, max_points: int, field_name: str) -> None:
    """Refuse a cloud of more than ``max_points`` points: called with the count a header declares, before
    the body is read, so the refusal costs nothing whatever the file claims."""
    if n > max_points:
        raise InputError(
            source,
            f"too many points; raise {MAX_POINTS_ENV} to allow more",
            expected=f"at most {max_points:,} per cloud",
            got=f"{n:,}",
            field=clip_token(field_name),
        )


def _max_inflated_bytes(max_points: int, clouds: int) -> int:
    """Most uncompressed bytes a file holding ``clouds`` clouds within the point cap can need."""
    return clouds * max_points * _BYTES_PER_POINT + _ARCHIVE_SLACK


def _check_inflated_total(source: str, declared: int, max_points: int, clouds: int, what: str) -> None:
    """Refuse a file whose declared uncompressed size exceeds what ``clouds`` capped clouds need."""
    limit = _max_inflated_bytes(max_points, clouds)
    if declared > limit:
        raise InputError(
            source,
            f"{what} too large when inflated; raise {MAX_POINTS_ENV} to allow more",
            expected=f"at most {limit:,} bytes uncompressed ({clouds} x {max_points:,} points)",
            got=f"{declared:,} bytes declared",
        )


def _short(exc: BaseException, limit: int = 200) -> str:
    """A one-line, bounded description of ``exc`` for an error message."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[0] if lines else ""
    text = text or type(exc).__name__
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return text


def check_coordinate_range(
    xyz: np.ndarray, source: str, field_name: str, max_abs_coord: float = DEFAULT_MAX_ABS_COORD
) -> None:
    """Refuse (finite) coordinates farther than ``max_abs_coord`` metres from the origin.

    Such values are unit or format errors (millimetres, garbage bytes read as floats); let through, they
    fail far downstream and obscurely ("SVD did not converge"). Shared by :func:`read_cloud` and
    :func:`gegs.data.pairs.validate_cloud_arrays` so both refuse with the same message.
    """
    if xyz.size == 0:
        return
    max_abs = max(float(np.max(xyz)), -float(np.min(xyz)))  # float first: -min of unsigned ints wraps
    if max_abs > max_abs_coord:
        hint = ("coordinates look like they are not in metres (millimetres? divide by 1000)"
                if max_abs <= max_abs_coord * 1000 else "coordinates look like they are not in metres")
        raise InputError(
            source,
            f"coordinates out of range: {hint}",
            expected=f"|coord| <= {max_abs_coord:g} m",
            got=f"max |coord| = {max_abs:.4g}",
            field=field_name,
        )
