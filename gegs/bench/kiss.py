"""KISS-Matcher's global registration (Lim et al., ICRA 2025; ``pip install 'gegs[bench]'``) as a benchmark
baseline: its voxelization, FasterPFH features, mutual matching, ROBIN pruning and GNC-TLS solver, from
the raw clouds, at the 5 cm voxel of the FPFH + RANSAC baseline (``gegs.baselines.fpfh_ransac``).

It runs in a helper process (``_kiss_server.py``, started once per benchmark process and kept) because
KISS-Matcher 1.0.2 segfaults on clouds with (nearly) no FPFH keypoints: a crash there kills the helper,
this module raises :class:`KissMatcherCrashed` (the benchmark records the pair's row with ``error``) and
the next call starts a new helper (a fresh interpreter: a child forked from a benchmark process with
torch and Open3D loaded hung in KISS-Matcher, measured). The seconds are KISS-Matcher's own, timed inside the helper; the
round trip (pickling the clouds through a pipe, ~10 ms; the first call also starts the helper) is
reported apart as ``ipc_seconds``.

Threads: every core by default (as Open3D's and small_gicp's baselines), KISS-Matcher as shipped. Its
TBB-parallel matching is then not repeatable: on a 2-core machine the same pair gave two poses over
five runs (1.42 / 0.78 deg). ``GEGS_KISS_THREADS=1`` pins the helper to one core, which made it
repeatable (5 of 5 identical, on both test pairs), another pose than the 2-thread runs, and on that
loaded 2-core machine no slower.
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gegs.types import PointCloud

VOXEL = 0.05  # fpfh_ransac's voxel (the Open3D tutorial's 5 cm)
THREADS_ENV = "GEGS_KISS_THREADS"  # cores for KISS-Matcher (unset or 0: all)
TIMEOUT_S = 600.0
_SERVER = Path(__file__).with_name("_kiss_server.py")


class KissMatcherCrashed(RuntimeError):
    """The helper process died (a signal) or timed out on a pair."""


@dataclass
class KissResult:
    T: np.ndarray  # (4, 4) src -> tgt; the identity when ``valid`` is False
    valid: bool  # KISS-Matcher's own verdict (RegistrationSolution.valid)
    seconds: float  # estimate(), inside the helper
    seconds_features: float  # of ``seconds``: voxelization + FasterPFH (KISS-Matcher's clocks)
    n_inliers: int  # GNC's inliers
    n_rotation_inliers: int
    correspondences: tuple[np.ndarray, np.ndarray]  # the putative (mutual FasterPFH) matches, KISS-Matcher's order
    n_pruned: int = 0  # of those, the ones ROBIN kept
    clocks: dict[str, float] = field(default_factory=dict)
    ipc_seconds: float = 0.0
    threads: int = 0  # the helper's cores (0: all)


def available() -> bool:
    return importlib.util.find_spec("kiss_matcher") is not None


def _threads() -> int:
    v = os.environ.get(THREADS_ENV, "").strip()
    try:
        return max(0, int(v)) if v else 0
    except ValueError:
        raise ValueError(f"{THREADS_ENV} must be a whole number of cores, got {v!r}") from None


class _Helper:
    def __init__(self, threads: int) -> None:
        self.threads = threads
        self.proc = subprocess.Popen([sys.executable, "-I", str(_SERVER), str(threads)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE)

    def call(self, voxel: float, src: np.ndarray, tgt: np.ndarray, timeout: float) -> dict[str, Any]:
        watchdog = threading.Timer(timeout, self.proc.kill)
        watchdog.start()
        try:
            pickle.dump((voxel, src, tgt), self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.flush()
            return pickle.load(self.proc.stdout)
        except (EOFError, BrokenPipeError, pickle.UnpicklingError):
            rc = self.proc.wait()
            why = f"timed out after {timeout:.0f} s" if rc == -signal.SIGKILL and not watchdog.is_alive() else (
                f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exited with status {rc}")
            raise KissMatcherCrashed(f"KISS-Matcher's process {why} on this pair "
                                     f"({len(src)} / {len(tgt)} points at a {voxel} m voxel)") from None
        finally:
            watchdog.cancel()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()


_HELPER: list[_Helper] = []


def _close() -> None:
    while _HELPER:
        _HELPER.pop().close()


atexit.register(_close)


def kiss_matcher(src: PointCloud, tgt: PointCloud, voxel: float = VOXEL, timeout: float = TIMEOUT_S) -> KissResult:
    """KISS-Matcher's global registration of ``src`` onto ``tgt`` (raw clouds; it voxelizes at ``voxel``).
    Raises ImportError when kiss_matcher is not installed, :class:`KissMatcherCrashed` when it crashed."""
    if not available():
        raise ImportError("kiss_matcher is not installed: pip install 'gegs[bench]'")
    threads = _threads()
    if _HELPER and (_HELPER[0].proc.poll() is not None or _HELPER[0].threads != threads):
        _HELPER.pop().close()
    if not _HELPER:
        _HELPER.append(_Helper(threads))
    t0 = time.perf_counter()
    try:
        rep = _HELPER[0].call(float(voxel), np.ascontiguousarray(src.xyz, np.float32),
                              np.ascontiguousarray(tgt.xyz, np.float32), timeout)
    except KissMatcherCrashed:
        _HELPER.clear()
        raise
    except BaseException:  # interrupted mid-request: the pipe is out of step, so the helper goes
        _HELPER.pop().proc.kill()
        raise
    ipc = time.perf_counter() - t0 - rep.get("seconds", 0.0)
    if "error" in rep:
        raise RuntimeError(f"KISS-Matcher: {rep['error']}")
    T = np.eye(4)
    if rep["valid"]:
        T[:3, :3], T[:3, 3] = rep["R"], rep["t"]
    c = rep["clocks"]
    feats = min(rep["seconds"], c["processing"] + c["extraction"])
    return KissResult(T, rep["valid"], rep["seconds"], feats, rep["n_inliers"], rep["n_rotation_inliers"],
                      rep["corr"], rep["n_pruned"], c, max(0.0, ipc), threads)
