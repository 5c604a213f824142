""":func:`read_transform`: a 4x4 rigid transform from a path, or from its text or bytes content.

A transform is not a cloud: it has its own sources (a path or pasted text), its own parsing (16 or 12
numbers) and its own checks (orthonormal rotation, last row ``0 0 0 1``); it shares with the cloud readers
only the ``.npy`` header check and the message bounds.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np

from gegs.errors import InputError
from gegs.io.arrays import _check_numeric
from gegs.io.limits import _short, clip_token
from gegs.io.numpy_files import _np_load, read_npy_header

# ``\d+(?:\.\d*)?`` rather than ``\d+\.?\d*``: the latter can split a digit run between its two parts in
# every way, so a long run that fails at its end backtracks quadratically.
_NUMLIKE = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf|infinity)",
                      re.IGNORECASE)
_TRANSFORM_SPLIT = re.compile(r"[\s,;\[\]()]+")


def _looks_like_transform_text(s: str) -> bool:
    if "\n" in s:
        return True
    tokens = [t for t in _TRANSFORM_SPLIT.split(s) if t]
    return len(tokens) >= 12 or (len(tokens) >= 2 and all(_NUMLIKE.fullmatch(t) for t in tokens))


def read_transform(source: str | Path | bytes) -> np.ndarray:
    """A 4x4 rigid transform (float64) from a file path, or from its text/bytes content.

    Accepts 16 numbers (4x4) or 12 (3x4, last row ``0 0 0 1`` implied), separated by whitespace, commas or
    semicolons (brackets are ignored; ``#`` starts a comment). A ``.npy`` path is loaded as an array.
    The rotation must be orthonormal to within 1e-3 with det +1 and the last row must be ``0 0 0 1``.

    Raises:
        InputError: labelled with the path, or ``"transform"`` for raw text.
    """
    label = "transform"
    path: Path | None = None
    text: str | None = None
    if isinstance(source, (bytes, bytearray)):
        try:
            text = bytes(source).decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(label, "transform is not text", expected="16 numbers", got="binary data") from None
    elif isinstance(source, Path):
        path = source
    elif isinstance(source, str):
        if "\n" not in source and len(source) < 4096 and os.path.exists(source):
            path = Path(source)
        elif _looks_like_transform_text(source):
            text = source
        else:
            path = Path(source)
    else:
        raise InputError(label, "unsupported transform source", expected="a path, str or bytes",
                         got=type(source).__name__)

    values: list[float] | np.ndarray
    if path is not None:
        label = str(source)
        try:
            exists = path.exists()
        except OSError as e:  # e.g. ENAMETOOLONG: text that is no path at all
            raise InputError(clip_token(label, 200),
                             f"not a transform: {e.strerror or type(e).__name__}") from None
        if not exists:
            raise InputError(clip_token(label, 200), "file not found")  # may be text that is no path at all
        if path.is_dir():
            raise InputError(label, "is a directory, not a file")
        try:
            if path.stat().st_size == 0:
                raise InputError(label, "empty file (0 bytes)")
            if path.suffix.lower() == ".npy":
                with open(path, "rb") as f:
                    shape, _, _ = read_npy_header(f, label, "array")
                if math.prod(shape) > 16:  # refuse before np.load allocates what the header claims
                    raise InputError(label, "wrong number of values for a transform",
                                     expected="16 (a 4x4 matrix) or 12 (3x4)", got=f"{math.prod(shape):,}")
                a = _np_load(path, label, "4x4 array")
                _check_numeric(np.asarray(a), label, "array")
                values = np.asarray(a, dtype=np.float64).ravel()
            else:
                data = path.read_bytes()
                try:
                    text = data.decode("utf-8")
                except UnicodeDecodeError:
                    raise InputError(label, "transform file is not text", expected="16 numbers",
                                     got="binary data") from None
        except InputError:
            raise
        except (OSError, ValueError, EOFError) as e:
            raise InputError(label, f"cannot read transform: {_short(e)}") from e
    if text is not None:
        values = []
        for lineno, line in enumerate(text.splitlines(), start=1):
            line = line.split("#", 1)[0]
            for tok in _TRANSFORM_SPLIT.split(line):
                if not tok:
                    continue
                try:
                    values.append(float(tok))
                except ValueError:
                    raise InputError(label, f"non-numeric value in transform on line {lineno}", expected="numbers",
                                     got=repr(tok[:40])) from None
    arr = np.asarray(values, dtype=np.float64).ravel()
    if arr.size == 12:
        arr = np.concatenate([arr, [0.0, 0.0, 0.0, 1.0]])
    if arr.size != 16:
        raise InputError(label, "wrong number of values for a transform",
                         expected="16 (a 4x4 matrix) or 12 (3x4)", got=int(arr.size))
    T = arr.reshape(4, 4)
    if not np.isfinite(T).all():
        raise InputError(label, "transform contains NaN/Inf", expected="finite numbers",
                         got=f"{int((~np.isfinite(T)).sum())} non-finite values")
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        raise InputError(label, "not a rigid transform: last row is not 0 0 0 1", expected="0 0 0 1",
                         got=" ".join(f"{v:g}" for v in T[3]), field="row 4")
    R = T[:3, :3]
    orth_err = float(np.abs(R.T @ R - np.eye(3)).max())
    if orth_err > 1e-3:
        raise InputError(label, "not a rigid transform: rotation is not orthonormal",
                         expected="max |R^T R - I| <= 1e-3", got=f"{orth_err:.3g}", field="rotation")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > 1e-3:
        raise InputError(label, "not a rigid transform: rotation determinant is not +1"
                         + (" (a reflection)" if det < 0 else ""), expected="det(R) = +1", got=f"{det:.4g}",
                         field="rotation")
    return T.copy()
