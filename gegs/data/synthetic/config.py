"""Seeds (evaluation seeds are reserved), the generator's configuration and camera intrinsics.

Part of :mod:`gegs.data.synthetic` (its docstring describes the whole generator)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gegs.errors import ConfigError

# Seeds at or above this are reserved for evaluation; training-set generators must skip them.
EVAL_SEED_START = 9000

# Seed used by :func:`demo_pair` (a training-range seed; the demo is not an evaluation pair).
DEMO_SEED = 0
DEMO_OVERLAP = 0.5

# Search tolerances on the measured (min-side) overlap.
_TOL_GOAL = 0.008  # stop searching a path once this close
_TOL_ACCEPT = 0.02  # accept a path's best when this close (else try another path)
_TOL_LAST = 0.05  # after all paths, accept the overall best when this close, else ConfigError
_MAX_EVALS = 18  # overlap evaluations per path

_STREAMS = ("scene", "camera", "motion", "noise_src", "noise_tgt", "exposure")


def is_eval_seed(seed: int) -> bool:
    """True for seeds reserved for evaluation (``seed >= EVAL_SEED_START``)."""
    return int(seed) >= EVAL_SEED_START


def training_seeds(n: int, start: int = 0) -> list[int]:
    """``n`` consecutive training seeds from ``start``, never reaching the evaluation range.

    Raises:
        ConfigError: when ``start < 0`` or ``start + n`` would reach ``EVAL_SEED_START``.
    """
    if start < 0 or n < 0 or start + n > EVAL_SEED_START:
        raise ConfigError(
            f"training seeds [{start}, {start + n}) must lie in [0, {EVAL_SEED_START}): "
            f"seeds >= {EVAL_SEED_START} are reserved for evaluation"
        )
    return list(range(start, start + n))


def _streams(seed: int) -> dict[str, np.random.SeedSequence]:
    """Independent named sub-streams of one seed (spawned once, so each is fixed by the seed)."""
    root = np.random.SeedSequence(int(seed))
    return dict(zip(_STREAMS, root.spawn(len(_STREAMS)), strict=True))


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


@dataclass
class SynthConfig:
    """Everything that shapes a synthetic pair; every field has a default.

    Attributes:
        overlap: requested 3DMatch-convention overlap of the pair (min of the two sides), in
            [0.1, 0.9]. The result lands within about +-0.01 (guaranteed +-0.05, else ConfigError).
        seed: non-negative int; seeds >= 9000 are reserved for evaluation.
        width, height: image size in pixels, each in [16, 1280]. 320 x 240 with ``voxel=0.015``
            gives 20-70k points per scan (mostly 35-60k).
        fx_scale: focal length in units of ``width`` (``fx = fy = fx_scale * width``), in
            [0.4, 2.0]; 0.9 is ~58 deg horizontal field of view, like a Kinect.
        voxel: voxel size (m) of the returned clouds, in [0.002, 0.1] (1.5 cm: about a pixel's
            footprint at 4 m; smaller voxels barely add points at this resolution).
        min_depth, max_depth: kept depth range (m); 0.1 <= min_depth < max_depth <= 20.
        depth_noise: constant part ``a`` (m) of the depth noise ``sigma = a + b z^2``, in [0, 0.05].
        depth_noise_quad: quadratic part ``b`` (1/m), in [0, 0.02]. Both 0 disables depth noise.
        color_noise: per-pixel Gaussian color noise sigma (0-1 scale) before voxel averaging, in
            [0, 0.3]; 0 disables.
        exposure_change: strength of the target scan's exposure change in [0, 1] (bool accepted:
            True = 1, False = 0). At 1 the per-channel gains span about [0.8, 1.25] and the offsets
            [-0.03, 0.03]; 0 disables.
        lighting: strength in [0, 1] of the view-independent diffuse lighting (0 = flat textures).
        room_x, room_y: ranges (m) of the room's floor sides, within [2, 15].
        room_height: range (m) of the ceiling height, within [2, 6].
        ceiling: build a ceiling (else rays that go up see nothing).
        n_furniture: inclusive range of furniture pieces, within [0, 20].
        max_paths: re-seeded camera-2 paths tried before giving up, in [1, 20].
        grazing_dropout: Kinect-like missing returns at grazing incidence, in [0, 1]: a pixel whose
            ray meets the surface at incidence cosine c is lost with probability
            ``grazing_dropout * clip((0.35 - c) / 0.35, 0, 1)`` (0 = off, the default).
        dark_dropout: missing returns on dark surfaces, in [0, 1]: lost with probability
            ``dark_dropout * clip((0.15 - luminance) / 0.15, 0, 1)`` (0 = off).
        depth_quantization: disparity quantization of a structured-light sensor, in [0, 0.01]
            (1/m): 1/z is rounded to multiples of it, so depth comes in steps of about
            ``depth_quantization * z^2`` (Kinect v1: ~0.0028; 0 = off).
        white_balance: strength in [0, 1] of a per-channel white-balance change of the *source*
            scan (gains within about [0.85, 1.18]), on top of the target's exposure change (0 = off).
    """

    overlap: float = 0.5
    seed: int = 0
    width: int = 320
    height: int = 240
    fx_scale: float = 0.9
    voxel: float = 0.015
    min_depth: float = 0.1
    max_depth: float = 4.5
    depth_noise: float = 0.001
    depth_noise_quad: float = 0.0008
    color_noise: float = 0.02
    exposure_change: float | bool = 1.0
    lighting: float = 1.0
    room_x: tuple[float, float] = (3.5, 6.0)
    room_y: tuple[float, float] = (3.0, 5.0)
    room_height: tuple[float, float] = (2.4, 3.0)
    ceiling: bool = True
    n_furniture: tuple[int, int] = (3, 7)
    max_paths: int = 6
    grazing_dropout: float = 0.0
    dark_dropout: float = 0.0
    depth_quantization: float = 0.0
    white_balance: float = 0.0

    def validate(self) -> SynthConfig:
        """Check every field; raises ConfigError naming the first bad one. Returns self."""

        def bad(name: str, expected: str) -> ConfigError:
            return ConfigError(f"SynthConfig.{name}: expected {expected}, got {getattr(self, name)!r}")

        def num(name: str, lo: float, hi: float) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise bad(name, f"a number in [{lo}, {hi}]")
            if not (math.isfinite(float(v)) and lo <= float(v) <= hi):
                raise bad(name, f"a number in [{lo}, {hi}]")

        def integer(name: str, lo: int, hi: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= int(v) <= hi:
                raise bad(name, f"an integer in [{lo}, {hi}]")

        def span(name: str, lo: float, hi: float) -> None:
            v = getattr(self, name)
            try:
                a, b = (float(x) for x in v)
            except (TypeError, ValueError):
                raise bad(name, f"a (low, high) pair within [{lo}, {hi}]") from None
            if not (lo <= a <= b <= hi):
                raise bad(name, f"a (low, high) pair with {lo} <= low <= high <= {hi}")

        num("overlap", 0.1, 0.9)
        integer("seed", 0, 2**63 - 1)
        integer("width", 16, 1280)
        integer("height", 16, 1280)
        num("fx_scale", 0.4, 2.0)
        num("voxel", 0.002, 0.1)
        num("min_depth", 0.1, 20.0)
        num("max_depth", 0.1, 20.0)
        if self.max_depth <= self.min_depth:
            raise bad("max_depth", f"more than min_depth={self.min_depth}")
        num("depth_noise", 0.0, 0.05)
        num("depth_noise_quad", 0.0, 0.02)
        num("color_noise", 0.0, 0.3)
        if not isinstance(self.exposure_change, bool):
            num("exposure_change", 0.0, 1.0)
        num("lighting", 0.0, 1.0)
        span("room_x", 2.0, 15.0)
        span("room_y", 2.0, 15.0)
        span("room_height", 2.0, 6.0)
        span("n_furniture", 0, 20)
        integer("max_paths", 1, 20)
        num("grazing_dropout", 0.0, 1.0)
        num("dark_dropout", 0.0, 1.0)
        num("depth_quantization", 0.0, 0.01)
        num("white_balance", 0.0, 1.0)
        return self

    @property
    def exposure_strength(self) -> float:
        return float(self.exposure_change) if not isinstance(self.exposure_change, bool) else (
            1.0 if self.exposure_change else 0.0
        )


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics, OpenCV convention (pixel (u, v) = column, row; centres at integers)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_config(cls, config: SynthConfig, scale: float = 1.0) -> Intrinsics:
        """The config's camera, optionally at a reduced resolution ``scale`` (same field of view)."""
        w = max(4, int(round(config.width * scale)))
        h = max(4, int(round(config.height * scale)))
        f = config.fx_scale * w
        return cls(w, h, f, f, (w - 1) / 2.0, (h - 1) / 2.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def as_dict(self) -> dict[str, float]:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy}

    def ray_dirs(self) -> np.ndarray:
        """(H*W, 3) camera-frame ray directions with z = 1 (row-major over the image)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)
        return d.reshape(-1, 3)
