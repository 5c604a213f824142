"""Old import path of the benchmark runs, kept as a thin re-export: the runs and their routes
(``/bench``, ``/bench/{run}/report``, ``/bench/open``) live in :mod:`app.routes.bench`."""

from app.routes.bench import BenchRuns, router  # noqa: F401
