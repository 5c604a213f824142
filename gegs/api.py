"""The Python API: ``gegs.register(source, target)`` on the clouds users already hold.

``source`` and ``target`` may each be (see :func:`as_cloud`):

- an ``open3d.geometry.PointCloud`` (or ``open3d.t.geometry.PointCloud``); its colors are used when present;
- an ``(N, 3)`` xyz or ``(N, 6)`` xyz+rgb numpy array or torch tensor (positions in metres; colors by
  :data:`gegs.types.COLOR_RULE`: integer colors are 0-255, float colors are [0, 1] unless a value is above
  1, then the whole array is 0-255);
- a :class:`gegs.PointCloud`;
- a path any reader accepts (``.ply .pcd .npy .npz .xyzrgb .txt .pth``, :func:`gegs.io.read_cloud`).

The result is the pipeline's one :class:`~gegs.pipeline.RegistrationResult`, which carries Open3D's names:
``transformation`` (the same array as ``transform``), ``fitness`` and ``inlier_rmse``, computed as
``open3d.pipelines.registration.evaluate_registration`` defines them, on the clouds as passed, at
``max_correspondence_distance`` (default twice ``config.preprocess.voxel``: 5 cm with the defaults).
Code written for Open3D's ``RegistrationResult`` reads ours unchanged.

Every input is checked before any work; a bad one raises :class:`~gegs.errors.InputError` whose
one-line message starts with the argument's name (``source``, ``target``, ``init``, ...); a bad
config, matcher or device raises :class:`~gegs.errors.ConfigError`.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from gegs import pipeline as _pipeline
from gegs.config import RegistrationConfig
from gegs.errors import ConfigError, InputError
from gegs.events import Observer
from gegs.types import Pair, PointCloud, cloud_from_arrays, open3d_arrays

DISTANCE_VOXELS = _pipeline.FITNESS_VOXELS
"""Default ``max_correspondence_distance`` of ``fitness``/``inlier_rmse``, in ``config.preprocess.voxel``."""

_KINDS = ("an Open3D PointCloud, an (N, 3) or (N, 6) numpy array or torch tensor, a gegs.PointCloud or a "
          "path to a cloud file")


RegistrationResult = _pipeline.RegistrationResult
"""The pipeline's one result type (Open3D's ``transformation``, ``fitness``, ``inlier_rmse`` included)."""


def evaluate_registration(source: Any, target: Any, max_correspondence_distance: float,
                          transformation: Any) -> tuple[float, float]:
    """``(fitness, inlier_rmse)`` of ``transformation`` as Open3D's ``evaluate_registration`` computes them.

    For every source point moved by ``transformation``, its nearest target point counts when it is
    closer than ``max_correspondence_distance``; fitness = count / source points, inlier_rmse = the RMS
    of those distances (both 0 when nothing counts). ``source``/``target``: anything :func:`as_cloud`
    takes (the arguments are Open3D's, in Open3D's order).
    """
    d = _distance(max_correspondence_distance)
    T = _transform(transformation, "transformation")
    from gegs.metrics import fitness

    return fitness(_points(source, "source"), _points(target, "target"), T, d)


def as_cloud(obj: Any, argument: str, *, min_points: int | None = None) -> PointCloud:
    """``obj`` (any input :func:`register` takes) as a checked :class:`PointCloud` named after it.

    Raises:
        InputError: the message starts with ``argument``: an unsupported type, a wrong shape, NaN/Inf,
            too few points (fewer than :data:`gegs.io.DEFAULT_MIN_POINTS`), colors out of range; for
            a path, the reader's error prefixed with ``argument``.
    """
    return _checked(obj, argument, min_points)[0]


def _checked(obj: Any, argument: str, min_points: int | None = None) -> tuple[PointCloud, np.ndarray]:
    """The checked cloud and its positions as passed, in float64 (what fitness is computed on)."""
    from gegs.io import DEFAULT_MAX_ABS_COORD, DEFAULT_MIN_POINTS, read_cloud

    n_min = DEFAULT_MIN_POINTS if min_points is None else min_points
    kw = {"min_points": n_min, "max_abs_coord": DEFAULT_MAX_ABS_COORD}
    if isinstance(obj, (str, os.PathLike)):
        try:
            cloud = read_cloud(obj, min_points=n_min)
        except InputError as e:
            raise InputError(f"{argument} {str(e.source)!r}", e.problem, expected=e.expected, got=e.got,
                             field=e.field) from None
        return cloud, cloud.xyz.astype(np.float64)
    if isinstance(obj, Pair):
        raise InputError(argument, "a gegs.Pair is two clouds", expected="one cloud (gegs.register_pair takes a Pair)",
                         got="a gegs.Pair")
    if isinstance(obj, PointCloud):
        cloud = cloud_from_arrays(obj.xyz, obj.rgb, argument, name=obj.name or argument, **kw)
        cloud.warnings[:0] = obj.warnings
        return cloud, np.asarray(obj.xyz, dtype=np.float64)
    torch = sys.modules.get("torch")  # a tensor exists only once torch is imported
    if torch is not None and isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu()
        obj = (obj.double() if obj.dtype == torch.bfloat16 else obj).numpy()  # numpy has no bfloat16
    if isinstance(obj, np.ndarray):
        if obj.ndim != 2 or obj.shape[1] not in (3, 6):
            raise InputError(argument, "wrong array shape", expected="(N, 3) xyz or (N, 6) xyz+rgb",
                             got=f"shape {obj.shape}")
        xyz, rgb = obj[:, :3], (obj[:, 3:] if obj.shape[1] == 6 else None)
    else:
        try:
            xyz, rgb = open3d_arrays(obj, argument)
        except InputError:
            raise InputError(argument, "unsupported type", expected=_KINDS, got=type(obj).__name__) from None
    cloud = cloud_from_arrays(xyz, rgb, argument, name=argument, **kw)
    return cloud, np.asarray(xyz, dtype=np.float64)


def _checked_pair(pair: Any) -> tuple[Pair, np.ndarray, np.ndarray]:
    if not isinstance(pair, Pair):
        raise InputError("pair", "not a gegs.Pair", expected="a gegs.Pair or a pair .npz path (gegs.load_pair)",
                         got=type(pair).__name__)
    src, src64 = _checked(pair.src, "pair.src")
    tgt, tgt64 = _checked(pair.tgt, "pair.tgt")
    return Pair(src, tgt, pair.T_gt, pair.meta, name=pair.name), src64, tgt64


def _points(obj: Any, argument: str) -> np.ndarray:
    return _checked(obj, argument, min_points=0)[1]


def _transform(T: Any, argument: str) -> np.ndarray:
    from gegs.data.pairs import validate_transform

    torch = sys.modules.get("torch")
    if torch is not None and isinstance(T, torch.Tensor):
        T = T.detach().cpu().numpy()
    try:
        return validate_transform(T, argument, field=None)
    except (TypeError, ValueError) as e:
        raise InputError(argument, "not a 4x4 array", expected="a rigid (4, 4) transform",
                         got=type(T).__name__) from e


def _distance(d: Any, config: RegistrationConfig | None = None) -> float:
    if d is None:
        return DISTANCE_VOXELS * float((config or RegistrationConfig()).preprocess.voxel)
    ok = isinstance(d, (int, float, np.integer, np.floating)) and not isinstance(d, bool)
    if not ok or not (math.isfinite(float(d)) and float(d) > 0):
        raise InputError("max_correspondence_distance", "not a positive distance", expected="a number > 0 (m)",
                         got=repr(d))
    return float(d)


def _config(config: Any, *, device: str | None = None, matcher: str | None = None,
            coarse: str | None = None) -> RegistrationConfig:
    """The run's config (:func:`gegs.config.resolve`): a copy of ``config`` (a RegistrationConfig, a dict
    as in ``--config``, or None for the defaults) with the keyword overrides that were given applied,
    validated. The caller's object is never changed."""
    from gegs.config import resolve

    return resolve(config, {"device": device, "matcher": matcher, "coarse": coarse})


class Pipeline(_pipeline.Pipeline):
    """:class:`gegs.pipeline.Pipeline` for repeated runs (the matcher, its model and compiled kernels stay
    warm), taking any cloud :func:`register` takes and returning :class:`RegistrationResult` (with
    ``transformation``, ``fitness``, ``inlier_rmse``).

    ``Pipeline(config=None, observers=())`` as the base class; the ``Finished`` event observers get
    carries this same result.
    """

    def register(self, source: Any, target: Any, *, init: Any = None,
                 max_correspondence_distance: float | None = None, **kw: Any) -> RegistrationResult:
        """Register ``source`` onto ``target``; the arguments as :func:`register`'s. ``init`` is the fine
        stage's start pose and needs a config with ``coarse='none'`` (``gegs.register`` sets that itself).
        ``kw`` (``run_id``, ``cancel``) go to :meth:`run`."""
        src, src64 = _checked(source, "source")
        tgt, tgt64 = _checked(target, "target")
        T0 = self._init(init)
        d = _distance(max_correspondence_distance, self.config)
        pair = Pair(src, tgt, None, {}, name=f"{src.name}_to_{tgt.name}")
        return self._enriched(pair, src64, tgt64, d, init=T0, **kw)

    def run(self, pair: Pair, *, init: Any = None, max_correspondence_distance: float | None = None,
            **kw: Any) -> RegistrationResult:
        """:meth:`gegs.pipeline.Pipeline.run` on a checked ``pair``, with Open3D's fields in the result."""
        checked, src64, tgt64 = _checked_pair(pair)
        T0 = self._init(init)
        d = _distance(max_correspondence_distance, self.config)
        return self._enriched(checked, src64, tgt64, d, init=T0, **kw)

    def _init(self, init: Any) -> np.ndarray | None:
        if init is None:
            return None
        T0 = _transform(init, "init")
        if self.config.coarse != "none":
            raise ConfigError(f"init: a start pose is used only with coarse 'none' (this pipeline's coarse is "
                              f"{self.config.coarse!r}, which would ignore it); pass config.coarse='none', "
                              "or call gegs.register(..., init=T), which sets it")
        return T0

    def _enriched(self, pair: Pair, src64: np.ndarray, tgt64: np.ndarray, d: float,
                  **kw: Any) -> RegistrationResult:
        """The base run, with fitness measured on the positions as the caller passed them (float64)."""
        return super().run(pair, max_correspondence_distance=d, fitness_points=(src64, tgt64), **kw)


def register(source: Any, target: Any, *, config: RegistrationConfig | dict | None = None, init: Any = None,
             device: str | None = None, observers: list[Observer] | tuple = (), matcher: str | None = None,
             max_correspondence_distance: float | None = None) -> RegistrationResult:
    """Register ``source`` onto ``target``: the 4x4 mapping source into target's frame, and more.

    Args:
        source, target: each an ``open3d.geometry.PointCloud`` (colors used when present), an ``(N, 3)``
            xyz or ``(N, 6)`` xyz+rgb numpy array or torch tensor (metres; integer colors are 0-255, float
            colors [0, 1] unless a value is above 1, then 0-255), a :class:`gegs.PointCloud`, or a path any
            reader accepts (``.ply .pcd .npy .npz .xyzrgb .txt .pth``).
        config: a :class:`gegs.RegistrationConfig` (copied, never changed), a dict in its JSON form, or None
            for the defaults.
        init: a 4x4 start pose (numpy or torch). Given, the coarse stage is skipped (``coarse='none'``)
            and the fine stage refines from it, as Open3D's ICP starts from its ``init``.
        device: torch device (``"cpu"``, ``"cuda"``); None keeps the config's.
        observers: callables receiving the pipeline's typed events (``gegs.events``).
        matcher: sets ``config.matcher`` (any value ``gegs.config`` allows); None keeps the config's.
        max_correspondence_distance: the distance (m) of ``fitness``/``inlier_rmse``; default twice
            ``config.preprocess.voxel`` (0.05 m with the default config).

    Returns:
        :class:`RegistrationResult`: ``transform`` (also ``transformation``), ``success``, ``confidence``
        (calibrated P(pose correct)), ``outcome``, ``reason``, ``fitness``, ``inlier_rmse``, ``timings``, ... (``metrics`` stays empty: no ground truth here;
        :func:`register_pair` takes a pair that has one).

    Raises:
        InputError: a bad ``source``/``target``/``init``/``max_correspondence_distance`` (the message
            starts with that name), before any work.
        ConfigError: a bad ``config``, ``matcher`` or ``device``.
    """
    cfg = _config(config, device=device, matcher=matcher, coarse="none" if init is not None else None)
    src, src64 = _checked(source, "source")
    tgt, tgt64 = _checked(target, "target")
    T0 = None if init is None else _transform(init, "init")
    d = _distance(max_correspondence_distance, cfg)
    pipe = Pipeline(cfg, observers, warm=False)  # one registration: load only what it uses (Pipeline)
    pair = Pair(src, tgt, None, {}, name=f"{src.name}_to_{tgt.name}")
    return pipe._enriched(pair, src64, tgt64, d, init=T0)


def register_pair(pair: Pair | str | os.PathLike, *, config: RegistrationConfig | dict | None = None,
                  init: Any = None, device: str | None = None, observers: list[Observer] | tuple = (),
                  matcher: str | None = None, max_correspondence_distance: float | None = None
                  ) -> RegistrationResult:
    """:func:`register` on a :class:`gegs.Pair` or a pair ``.npz`` path (:func:`gegs.load_pair`): with the
    pair's ``T_gt``, ``result.metrics`` holds RRE, RTE and RMSE against it (inference never reads it)."""
    from gegs.data.pairs import load_pair

    cfg = _config(config, device=device, matcher=matcher, coarse="none" if init is not None else None)
    if isinstance(pair, (str, os.PathLike)):
        pair = load_pair(Path(pair))
    checked, src64, tgt64 = _checked_pair(pair)
    T0 = None if init is None else _transform(init, "init")
    d = _distance(max_correspondence_distance, cfg)
    return Pipeline(cfg, observers, warm=False)._enriched(checked, src64, tgt64, d, init=T0)

__all__ = ["DISTANCE_VOXELS", "Pipeline", "RegistrationResult", "as_cloud", "evaluate_registration", "register",
           "register_pair"]
