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

from importlib import import_module

# lazy: the CLI's parser reads gegs.bench.methods (numpy and gegs.types); the runner pulls scipy and
# the metrics, which `gegs register` must not pay for at start-up
_WHERE = {"DEFAULT_METHODS": "methods", "METHODS": "methods", "SWEEP_SAMPLES": "methods", "load_results": "runner",
          "run": "runner", "PairRef": "sources", "load": "sources", "resolve": "sources"}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(import_module(f"gegs.bench.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'gegs.bench' has no attribute {name!r}")
