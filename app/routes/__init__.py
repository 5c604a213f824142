"""The debugger's HTTP routes, one module a job: :mod:`~app.routes.server` (health, the rerun viewer),
:mod:`~app.routes.pairs`, :mod:`~app.routes.jobs`, :mod:`~app.routes.export` (a done job's files),
:mod:`~app.routes.events` (SSE), :mod:`~app.routes.scene` (the viser scene, its manual alignment and its
relay), :mod:`~app.routes.compare` (two runs of one pair) under ``/api``,
and :mod:`~app.routes.bench` (``/bench``). ``app.main.create_app`` includes :data:`ROUTERS` in this order."""

from app.routes import bench, compare, events, export, jobs, pairs, scene, server

ROUTERS = (server.router, pairs.router, jobs.router, export.router, events.router, scene.router,
           compare.router, bench.router)

__all__ = ["ROUTERS"]
