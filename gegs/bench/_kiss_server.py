"""The KISS-Matcher helper process (:mod:`gegs.bench.kiss` starts it; not for direct use).

Run as ``python -I gegs/bench/_kiss_server.py [THREADS]`` (THREADS > 0: pinned to that many cores, which
is how TBB's pool is sized; 0 or none: every core): it imports only the standard library, numpy and
kiss_matcher (not ``gegs``), reads pickled requests ``(voxel, src (N, 3) float32, tgt (M, 3) float32)``
from stdin and writes one pickled reply a request to the stdout it had at start. KISS-Matcher's own
prints go to stderr, so they never mix into the replies. It runs apart from the benchmark because
KISS-Matcher 1.0.2 segfaults on clouds with (nearly) no FPFH keypoints (a few dozen points, or points
sparser than its normal radius): here that ends this process alone, and the caller reports it.
"""

from __future__ import annotations

import os
import pickle
import sys
import time


def solve(voxel: float, src, tgt) -> dict:
    import kiss_matcher as km
    import numpy as np

    t0 = time.perf_counter()
    m = km.KISSMatcher(km.KISSMatcherConfig(voxel_size=float(voxel)))
    sol = m.estimate(src, tgt)
    wall = time.perf_counter() - t0
    # the putative matches: get_initial_correspondences() indexes FasterPFH's keypoints (measured: the
    # "keypoints from initial matching" are the set left after ROBIN's pruning, ~99% inliers, not these)
    ks, kt = (np.asarray(k, np.float64).reshape(-1, 3) for k in m.get_keypoints_from_faster_pfh())
    ij = np.asarray(m.get_initial_correspondences(), np.int64).reshape(-1, 2)
    if len(ij) and (ij.min() < 0 or ij[:, 0].max() >= len(ks) or ij[:, 1].max() >= len(kt)):
        ij = ij[:0]
    return {
        "R": np.asarray(sol.rotation, np.float64).reshape(3, 3), "t": np.asarray(sol.translation, np.float64).ravel(),
        "valid": bool(sol.valid), "seconds": wall,
        # KISS-Matcher's own stage clocks (seconds): voxelization, FasterPFH, matching, ROBIN, GNC solver
        "clocks": {"processing": m.get_processing_time(), "extraction": m.get_extraction_time(),
                   "matching": m.get_matching_time(), "rejection": m.get_rejection_time(),
                   "solver": m.get_solver_time()},
        "n_rotation_inliers": int(m.get_num_rotation_inliers()), "n_inliers": int(m.get_num_final_inliers()),
        "n_pruned": len(m.get_final_correspondences()),  # left after ROBIN
        "corr": (ks[ij[:, 0]], kt[ij[:, 1]]),  # the IR / FMR set, in KISS-Matcher's order
    }


def main() -> None:
    threads = int(sys.argv[1]) if len(sys.argv) > 1 else 0
    if threads > 0 and hasattr(os, "sched_setaffinity"):  # TBB sizes its pool by the affinity mask
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, set(cpus[:threads]))
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # C++ prints -> stderr
    inp = sys.stdin.buffer
    import kiss_matcher  # noqa: F401  (imported before the first request: its time is start-up, not the pair's)

    while True:
        try:
            voxel, src, tgt = pickle.load(inp)
        except EOFError:
            return
        try:
            reply = solve(voxel, src, tgt)
        except Exception as e:  # a Python-level error is a reply too
            reply = {"error": f"{type(e).__name__}: {e}"}
        pickle.dump(reply, out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()


if __name__ == "__main__":
    main()
