"""Reading ``.pth`` clouds (``torch.save``) without running the code a pickle may carry.

Legacy (pre-zip) streams of numpy arrays go through ``_SafeUnpickler``, which rebuilds numpy arrays and
plain containers only; streams holding tensors, and zip-format files, go through
``torch.load(weights_only=True)``. Kept apart because it is the only code that unpickles, which deserves
to be read on its own, and the only reader that imports torch (lazily).
"""

from __future__ import annotations

import codecs
import collections
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from gegs.errors import InputError
from gegs.io.arrays import _NO_COLOR_WARNING, _pick_arrays, _split_columns
from gegs.io.limits import _check_inflated_total, clip_token

# The first pickle of a legacy (pre-zip) torch.save stream is this magic number.
_TORCH_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C


class _NeedsTorch(Exception):
    """The legacy stream holds torch tensors: hand it to torch's own restricted (weights_only) loader."""


def _numpy_attr(submodule: str, name: str) -> Any:
    """``numpy._core.<submodule>.<name>`` (numpy >= 2), else ``numpy.core.<submodule>.<name>``."""
    core = getattr(np, "_core", None)
    mod = getattr(core, submodule, None) if core is not None else None
    if mod is None or not hasattr(mod, name):  # numpy < 2
        mod = getattr(np.core, submodule)
    return getattr(mod, name)


def _numpy_core_attr(name: str) -> Any:
    return _numpy_attr("multiarray", name)


def _numpy_numeric_attr(name: str) -> Any:
    return _numpy_attr("numeric", name)


_SAFE_GLOBALS: dict[tuple[str, str], Any] = {}
for _mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
    _SAFE_GLOBALS[(_mod, "_reconstruct")] = _numpy_core_attr("_reconstruct")
    _SAFE_GLOBALS[(_mod, "scalar")] = _numpy_core_attr("scalar")
for _mod in ("numpy.core.numeric", "numpy._core.numeric"):
    _SAFE_GLOBALS[(_mod, "_frombuffer")] = _numpy_numeric_attr("_frombuffer")
_SAFE_GLOBALS[("numpy", "ndarray")] = np.ndarray
_SAFE_GLOBALS[("numpy", "dtype")] = np.dtype
_SAFE_GLOBALS[("collections", "OrderedDict")] = collections.OrderedDict
# Python 2 byte strings (the dtype code 'b' in 3DMatch-era files) are pickled as _codecs.encode(s, 'latin1').
_SAFE_GLOBALS[("_codecs", "encode")] = codecs.encode


class _SafeUnpickler(pickle.Unpickler):
    """Rebuilds numpy arrays and plain containers only; any other global is refused before it is called."""

    def __init__(self, file: Any, source: str) -> None:
        super().__init__(file, encoding="latin1")
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        key = (module, name)
        if key in _SAFE_GLOBALS:
            return _SAFE_GLOBALS[key]
        if key[0].startswith("numpy.dtypes") and name.endswith("DType"):
            import numpy.dtypes as npd

            cls = getattr(npd, name, None)
            if isinstance(cls, type):
                return cls
        if module == "torch" or module.startswith("torch."):
            raise _NeedsTorch(f"{module}.{name}")
        qualname = clip_token(f"{module}.{name}")
        raise InputError(
            self._source,
            f"refusing to unpickle '{qualname}': only numpy arrays are allowed in .pth files",
            expected="numpy arrays / torch tensors",
            got="other pickled code",
        )

    def persistent_load(self, pid: Any) -> Any:
        raise _NeedsTorch("tensor storage")


def _load_legacy_pth(path: Path, source: str) -> Any:
    """A legacy torch.save stream: magic, protocol, sys info, object, storage keys (each a pickle)."""
    with open(path, "rb") as f:
        first = _SafeUnpickler(f, source).load()
        if isinstance(first, int) and not isinstance(first, bool) and first == _TORCH_LEGACY_MAGIC:
            _SafeUnpickler(f, source).load()  # protocol version
            _SafeUnpickler(f, source).load()  # sys info
            return _SafeUnpickler(f, source).load()
        return first  # a plain pickle of an array or dict


def _torch_load(path: Path, source: str) -> Any:
    """``torch.load(weights_only=True)`` with numpy arrays allow-listed; refusals become InputError."""
    import torch

    allow = [_numpy_core_attr("_reconstruct"), np.ndarray, np.dtype]
    allow += [type(np.dtype(c)) for c in "?bBhHiIlLqQefdg"]
    try:
        with torch.serialization.safe_globals(allow):
            return torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as e:
        msg = str(e)
        m = re.search(r"(?:[Uu]nsupported (?:global: )?GLOBAL) (\S+)", msg)
        if m:
            reason = f"refusing to unpickle '{clip_token(m.group(1))}'"
        else:
            m = re.search(r"but got (<[^>]+>)", msg)
            reason = f"refusing to unpickle {clip_token(m.group(1))}" if m else "refusing to unpickle it"
        raise InputError(source, f"unsafe or unsupported .pth content: {reason} (loaded with weights_only=True)",
                         expected="numpy arrays / torch tensors", got="other objects") from None


def _to_numpy(v: Any, source: str, key: str) -> np.ndarray:
    mod = type(v).__module__ or ""
    if mod.startswith("torch"):
        t = v.detach().cpu()
        if t.dtype.is_floating_point and t.element_size() < 4:
            t = t.float()
        return t.numpy()
    if isinstance(v, np.ndarray):
        return v
    raise InputError(source, "value is not an array", expected="a numpy array or torch tensor",
                     got=type(v).__name__, field=key)


def _read_pth(
    path: Path, source: str, max_points: int
) -> tuple[np.ndarray, np.ndarray | None, list[str], str, str]:
    if zipfile.is_zipfile(path):
        # torch's zip reader inflates deflated records too: cap what the directory declares first.
        with zipfile.ZipFile(path) as zf:
            declared = sum(i.file_size for i in zf.infolist())
        _check_inflated_total(source, declared, max_points, 1, ".pth archive")
        obj = _torch_load(path, source)
    else:
        try:
            obj = _load_legacy_pth(path, source)
        except _NeedsTorch:
            obj = _torch_load(path, source)
    if isinstance(obj, dict):
        keys = [k for k in obj if isinstance(k, str)]
        xyz, rgb, pk, ck = _pick_arrays(keys, lambda k: _to_numpy(obj[k], source, k), source, "the .pth dict")
    else:
        arr = _to_numpy(obj, source, "object")
        xyz, rgb = _split_columns(arr, source, "array")
        pk = ck = "array"
    warnings = [] if rgb is not None else [_NO_COLOR_WARNING]
    return xyz, rgb, warnings, pk, ck
