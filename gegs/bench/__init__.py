"""Benchmarks: every method on the same pairs in one run, the paper's metrics, a report, scale-out.

``gegs bench SPEC... --methods ... --json OUT --report DIR`` (see ``gegs bench --help``):

- :mod:`gegs.bench.sources`: dataset specs -> picklable pair recipes (npz pairs, RGB-D folders by overlap
  bin, synthetic bins, 3DMatch / 3DLoMatch / Color3DMatch scenes, KITTI odometry).
- :mod:`gegs.bench.methods`: GeGS and its ablations, Open3D FPFH + RANSAC, + colored ICP, + GICP
  (small_gicp); KISS-Matcher (:mod:`gegs.bench.kiss`), + the same ICPs.
- :mod:`gegs.bench.runner`: one task per pair on a process pool, in-process or on Ray; resumable JSON.
- :mod:`gegs.bench.summary`: IR, FMR, PIR, RR (RMSE and RRE/RTE), RRE, RTE, RMSE, seconds per stage,
  RANSAC sample sweep (Table 1), RR by overlap (Table 7).
- :mod:`gegs.bench.report`: offline HTML + markdown + PNG plots, failures linked to the debugger.

Speed and accuracy targets live here, never in timed unit tests; ratios come from one run.
"""

from gegs.bench.methods import DEFAULT_METHODS, METHODS, SWEEP_SAMPLES
from gegs.bench.runner import load_results, run
from gegs.bench.sources import PairRef, load, resolve

__all__ = ["DEFAULT_METHODS", "METHODS", "SWEEP_SAMPLES", "PairRef", "load", "load_results", "resolve", "run"]
