"""Running a benchmark: one task per pair (every method on it, interleaved), on a local process pool
(default), in this process, or on a Ray cluster; results saved after every pair, resumable.

- **Same numbers whichever executor ran them.** A task is a pure function of (pair recipe, methods,
  config): every method is deterministic for a given pair (seeded RANSAC, LGR, fixed subsets), so the
  per-pair rows are identical; only the seconds differ. Rows are merged in the run's pair order, so
  the JSON is the same pair for pair.
- **Nothing is lost.** The JSON is rewritten atomically after each finished pair. A rerun with the
  same ``--json`` skips the pairs already there (the methods and config must match, or it refuses and
  says why). A worker that dies (killed, out of memory) fails only its task: the process pool is
  rebuilt and the pair is retried up to ``retries`` times; Ray retries it on another worker
  (``max_retries``). A pair that still fails gets rows with ``error`` set, never a silent gap.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from gegs import metrics
from gegs.bench.methods import GEGS_SWITCHES, METHODS, MethodRun, cached_runner, method_config, sweep
from gegs.bench.sources import PairRef, load
from gegs.errors import GegsError
from gegs.files import atomic_write

FORMAT = "gegs-bench/1"


def evaluate(ref: PairRef, pair, method: str, run: MethodRun | None, error: str = "",
             gt_corr: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
    """One result row: errors against the ground truth, IR / PIR on the method's correspondences, seconds.
    ``gt_corr``: the pair's ground-truth correspondences (the RMSE's set), when scoring several poses."""
    row: dict[str, Any] = {"pair": ref.id, "dataset": ref.dataset, "bin": ref.bin, "overlap": ref.overlap,
                           "method": method, "error": error}
    if run is None:
        return row
    T, T_gt = np.asarray(run.T, np.float64), pair.T_gt
    info = pair.meta.get("info")
    pm = metrics.evaluate_pose(T, T_gt, pair.src.xyz, pair.tgt.xyz, info=np.asarray(info) if info is not None else None,
                               gt_corr=gt_corr)
    ir = None
    if run.correspondences is not None:
        ir = metrics.inlier_ratio(run.correspondences[0], run.correspondences[1], T_gt)
    row.update({"rre_deg": pm.rre_deg, "rte_m": pm.rte_m, "rmse_m": pm.rmse_m, "success": pm.success,
                "success_rmse": pm.success_rmse, "ir": ir, "pir": run.pir,
                "n_corr": None if run.correspondences is None else int(len(run.correspondences[0])),
                "reported_success": run.reported_success, "seconds": run.seconds, "T": T.tolist(), "extra": run.extra})
    if pair.meta.get("outdoor"):
        row["success_outdoor"] = bool(pm.rre_deg < metrics.OUTDOOR_RRE_DEG and pm.rte_m < metrics.OUTDOOR_RTE_M)
    return row


def bench_pair(ref_d: dict[str, Any], methods: list[str], config: dict | None, samples: list[int]) -> list[dict]:
    """The task: every method on one pair, then the RANSAC sample sweep on each method's correspondences.
    Module-level and fed plain dicts so a process pool or Ray can ship it."""
    ref = PairRef.from_dict(ref_d)
    if os.environ.get("GEGS_BENCH_CRASH_ONCE") == ref.id:  # fault injection for the tests: die once
        flag = Path(os.environ.get("GEGS_BENCH_CRASH_FLAG", "/tmp/gegs-bench-crash-flag"))
        if not flag.exists():
            flag.write_text("crashed")
            os._exit(17)
    try:
        pair = load(ref)
    except (GegsError, OSError, ValueError) as e:
        return [evaluate(ref, None, m, None, f"could not load the pair: {e}") for m in methods]
    rows = []
    swept: list[tuple[np.ndarray, np.ndarray]] = []  # correspondences already swept on this pair
    # the RMSE's ground-truth correspondences depend on the pair alone: found once, not once a pose
    gt_corr = None if pair.meta.get("info") is not None else metrics.gt_correspondences(pair.src.xyz, pair.tgt.xyz,
                                                                                         pair.T_gt)
    for m in methods:
        try:
            run = cached_runner(m, config if m in GEGS_SWITCHES else None)(pair)
        except Exception as e:  # one method failing on one pair is a result, not the end of the run
            rows.append(evaluate(ref, pair, m, None, f"{type(e).__name__}: {e}"))
            continue
        rows.append(evaluate(ref, pair, m, run, gt_corr=gt_corr))
        c = run.correspondences
        if samples and c is not None and len(c[0]) >= 3 and not any(
                len(a) == len(c[0]) and np.array_equal(a, c[0]) and np.array_equal(b, c[1]) for a, b in swept):
            # (ablations past the matcher, and the ICPs after FPFH + RANSAC, share their matcher's
            # correspondences: their sweep would be the same rows again, so the first method names it)
            swept.append(c)
            for n, (T, sec) in sweep(c, tuple(samples)).items():
                rows.append(evaluate(ref, pair, f"{m}@ransac{n}", MethodRun(T, {"model": 0.0, "pose": sec, "fine": 0.0,
                                                                                 "total": sec}), gt_corr=gt_corr))
    return rows


# ----------------------------------------------------------------------------------------- JSON
def _write_results(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(doc, indent=1, allow_nan=True))


def load_results(path: str | Path) -> dict[str, Any]:
    """A run's JSON (``format``, ``meta``, ``pairs``, ``rows``)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise GegsError(f"{path}: not a benchmark result ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise GegsError(f"{path}: not a benchmark result (expected format {FORMAT!r}, got {doc.get('format')!r})"
                        if isinstance(doc, dict) else f"{path}: not a benchmark result")
    return doc


def _meta(methods, config, samples, specs) -> dict[str, Any]:
    return {"methods": list(methods), "config": config or {}, "samples": list(samples), "specs": list(specs),
            "method_configs": {m: method_config(m, config) for m in methods if m in GEGS_SWITCHES}}


# --------------------------------------------------------------------------------------- execute
class _Serial:
    def run(self, tasks, on_done):
        for key, args in tasks:
            on_done(key, bench_pair(*args))


class _ProcessPool:
    """A spawn-context process pool; a dead worker breaks the pool, which is rebuilt and the unfinished
    pairs resubmitted (each at most ``retries`` more times)."""

    def __init__(self, workers: int, retries: int = 2) -> None:
        self.workers, self.retries = max(1, workers), retries

    def run(self, tasks, on_done):
        import multiprocessing as mp
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from concurrent.futures.process import BrokenProcessPool

        pending = dict(tasks)
        tries = {k: 0 for k in pending}
        while pending:
            with ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                     initializer=_worker_init, initargs=(self.workers,)) as pool:
                futs = {pool.submit(bench_pair, *args): key for key, args in pending.items()}
                broken = False
                while futs:
                    done, _ = wait(futs, return_when=FIRST_COMPLETED)
                    for f in done:
                        key = futs.pop(f)
                        try:
                            rows = f.result()
                        except BrokenProcessPool:
                            broken = True
                            tries[key] += 1
                            continue
                        pending.pop(key, None)
                        on_done(key, rows)
                    if broken:
                        break
                if broken:
                    for f in futs:  # the whole pool went down with the worker: not their fault
                        f.cancel()
            for key in [k for k, n in tries.items() if k in pending and n > self.retries]:
                args = pending.pop(key)
                ref = PairRef.from_dict(args[0])
                on_done(key, [evaluate(ref, None, m, None, f"the worker died {tries[key]} times on this pair")
                              for m in args[1]])


def _worker_init(workers: int) -> None:
    import torch

    from gegs._malloc import tune_allocator

    tune_allocator()  # as the gegs command's own process (gegs/_malloc.py)

    torch.set_num_threads(max(1, (os.cpu_count() or 1) // workers))


class _Ray:
    """One Ray task per pair (``max_retries``: a killed worker's task reruns elsewhere)."""

    def __init__(self, address: str, retries: int = 3) -> None:
        self.address, self.retries = address, retries

    def run(self, tasks, on_done):
        try:
            import ray
        except ImportError:
            raise GegsError("--ray needs Ray: pip install 'gegs[ray]'") from None
        if not ray.is_initialized():
            # 'auto' (''): $RAY_ADDRESS, else a cluster `ray start` began on this machine, else a new local
            # instance (ray.init's own order); an address: that cluster
            ray.init(address=self.address or None, log_to_driver=False)
        remote = ray.remote(max_retries=self.retries, retry_exceptions=False)(bench_pair)
        futs = {remote.remote(*args): key for key, args in tasks}
        while futs:
            done, _ = ray.wait(list(futs), num_returns=1)
            for f in done:
                key = futs.pop(f)
                try:
                    rows = ray.get(f)
                except Exception as e:  # retries exhausted
                    args = dict(tasks)[key]
                    ref = PairRef.from_dict(args[0])
                    rows = [evaluate(ref, None, m, None, f"Ray: {type(e).__name__}: {e}") for m in args[1]]
                on_done(key, rows)


def executor(kind: str = "process", workers: int = 1, ray_address: str = "") -> Any:
    if kind == "serial":
        return _Serial()
    if kind == "process":
        return _ProcessPool(workers)
    if kind == "ray":
        return _Ray(ray_address)
    raise GegsError(f"unknown executor {kind!r} (expected process, serial or ray)")


def run(refs: list[PairRef], methods: Iterable[str], *, json_path: str | Path, config: dict | None = None,
        samples: Iterable[int] = (), specs: Iterable[str] = (), execute: Any = None,
        progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """Run (or resume) a benchmark; returns the result document (also at ``json_path``)."""
    methods = list(methods)
    for m in methods:
        if m not in METHODS:
            raise GegsError(f"--methods: unknown method {m!r} (expected some of {', '.join(METHODS)})")
    if not refs:
        raise GegsError("no pairs to benchmark")
    json_path = Path(json_path)
    meta = _meta(methods, config, list(samples), specs)
    done: dict[str, list[dict]] = {}
    if json_path.exists():
        old = load_results(json_path)
        if old["meta"]["methods"] != meta["methods"] or old["meta"]["config"] != meta["config"] \
                or old["meta"]["samples"] != meta["samples"]:
            raise GegsError(f"{json_path} holds a run with other methods, config or samples "
                            f"({old['meta']['methods']}); resume with the same ones or choose another --json")
        for r in old["rows"]:
            done.setdefault(r["pair"], []).append(r)
    order = [r.id for r in refs]
    doc = {"format": FORMAT, "meta": meta, "pairs": [r.to_dict() for r in refs], "rows": []}

    def save() -> None:
        doc["rows"] = [row for pid in order if pid in done for row in done[pid]]
        doc["meta"]["updated"] = time.strftime("%Y-%m-%d %H:%M:%S")
        _write_results(json_path, doc)

    todo = [r for r in refs if r.id not in done]
    n_total, n_done = len(refs), len(refs) - len(todo)
    if progress:
        progress(n_done, n_total, "")
    save()

    def on_done(key: str, rows: list[dict]) -> None:
        nonlocal n_done
        done[key] = rows
        n_done += 1
        save()
        if progress:
            progress(n_done, n_total, key)

    tasks = [(r.id, (r.to_dict(), methods, config, list(samples))) for r in todo]
    (execute or executor()).run(tasks, on_done)
    save()
    return doc


def print_progress(stream=sys.stderr) -> Callable[[int, int, str], None]:
    """A progress bar with an ETA (tqdm) on a terminal, one line per pair otherwise."""
    from tqdm import tqdm

    bar = None
    t0 = time.perf_counter()
    start = None

    def cb(k: int, n: int, key: str) -> None:
        nonlocal bar, start
        if bar is None:
            bar = tqdm(total=n, initial=k, desc="bench", unit="pair", file=stream, disable=not stream.isatty())
            start = k
            return
        bar.update(1)
        if not stream.isatty() and key:
            el = time.perf_counter() - t0
            eta = el / max(1, k - start) * (n - k)
            print(f"bench {k}/{n} {key} ({el:.0f} s, ETA {eta:.0f} s)", file=stream, flush=True)
        if k >= n:
            bar.close()

    return cb
