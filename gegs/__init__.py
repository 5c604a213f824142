"""GeGS: GeGS-PCR colored point-cloud registration (NeurIPS 2025), coarse to fine.

Public API (``import gegs`` stays light: the pipeline, torch and Open3D load on first use):

- :func:`gegs.register` ``(source, target, *, config=None, init=None, device=None, observers=(),
  matcher=None, max_correspondence_distance=None)``: source and target as Open3D point clouds, (N, 3) or
  (N, 6) numpy arrays or torch tensors, :class:`PointCloud` or file paths; the result has Open3D's
  ``transformation``, ``fitness`` and ``inlier_rmse`` beside ``transform``, ``success``, ``reason``, ...
- :func:`gegs.register_pair` (a :class:`Pair` or a pair ``.npz``, metrics against its ``T_gt``),
  :class:`gegs.Pipeline` (repeated runs, model and kernels kept warm), :class:`gegs.RegistrationConfig`
  (every default, ``gegs/config.py``), :class:`gegs.RegistrationResult`, :func:`gegs.load_pair`.
- :meth:`PointCloud.from_open3d` / :meth:`PointCloud.to_open3d`.
- :func:`gegs.io.read_cloud`, :func:`gegs.io.write_ply`: colored clouds from common formats.
- :func:`gegs.data.pairs.save_pair`: the npz pair format; :mod:`gegs.data.synthetic`: procedural colored
  scan pairs with a requested overlap; :mod:`gegs.metrics`: RRE, RTE, RMSE, RR, IR, FMR, PIR;
  :mod:`gegs.events`: the pipeline's typed events.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from gegs._open3d import defer_plotly
from gegs.errors import ConfigError, GegsError, InputError
from gegs.types import Pair, PointCloud

defer_plotly()  # Open3D, whenever it is imported, skips dash/plotly (gegs/_open3d.py)

if TYPE_CHECKING:
    from gegs.api import Pipeline, RegistrationResult, register, register_pair
    from gegs.config import RegistrationConfig
    from gegs.data.pairs import load_pair

__version__ = "0.1.0"

_LAZY = {
    "register": "gegs.api",
    "register_pair": "gegs.api",
    "Pipeline": "gegs.api",
    "RegistrationResult": "gegs.api",
    "RegistrationConfig": "gegs.config",
    "load_pair": "gegs.data.pairs",
}

__all__ = ["ConfigError", "GegsError", "InputError", "Pair", "PointCloud", "Pipeline", "RegistrationConfig",
           "RegistrationResult", "__version__", "load_pair", "register", "register_pair"]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'gegs' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
