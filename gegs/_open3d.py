"""Open3D without its plotting stack: ``import open3d`` spends about half its time (0.36 of 0.77 s
measured here) importing dash and plotly for ``open3d.visualization.draw_plotly``, which GeGS never
uses. :func:`defer_plotly` registers a stand-in for that one module before Open3D is imported; its
three functions import the real module on first call, so ``o3d.visualization.draw_plotly(...)`` still
works for a user who wants it. Open3D itself offers no switch for this (0.20: ``open3d/__init__.py``
imports ``open3d.visualization`` unconditionally).
"""

from __future__ import annotations

import importlib
import sys
import types

_NAME = "open3d.visualization.draw_plotly"
_FUNCS = ("get_plotly_fig", "draw_plotly", "draw_plotly_server")


def _real():
    mod = sys.modules.get(_NAME)
    if getattr(mod, "_gegs_stub", False):
        del sys.modules[_NAME]
    return importlib.import_module(_NAME)


def _forward(name: str):
    def call(*args, **kwargs):
        return getattr(_real(), name)(*args, **kwargs)

    call.__name__ = name
    call.__doc__ = f"Imports open3d's plotly helpers on first use, then calls {name}."
    return call


def defer_plotly() -> None:
    """Install the stand-in (only if Open3D is not imported yet, and only once)."""
    if "open3d" in sys.modules or _NAME in sys.modules:
        return
    stub = types.ModuleType(_NAME, "GeGS stand-in: imports open3d's plotly helpers on first use")
    stub._gegs_stub = True  # type: ignore[attr-defined]
    for f in _FUNCS:
        setattr(stub, f, _forward(f))
    sys.modules[_NAME] = stub
