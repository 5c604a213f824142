"""The rasterizer's pixel rules, in one place for every backend (numba, torch, dense).

A pixel ``(i, j)`` has its center at ``(j + 0.5, i + 0.5)``; with ``d = mean2d - center`` and
``s = 0.5 d^T conic d`` a Gaussian contributes ``alpha = min(ALPHA_MAX, opacity * exp(-s))`` when
``s <= S_MAX`` (its 3-sigma ellipse) and ``alpha >= ALPHA_MIN``; a pixel stops before the Gaussian that
would bring its transmittance to ``<= T_MIN``.

Kept apart from ``_numba_kernels`` so that the torch backend (and the fine stage when it does not
render) runs without importing Numba (issue #22: ~0.2 s of import and ~0.4 s of cached-kernel load
that a one-shot ``gegs register`` of a pair that never renders need not pay).
"""

ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
S_MAX = 4.5  # 0.5 * 3^2: the 3-sigma ellipse
BBOX_PAD = 1e-2  # pixels: the footprint box is conservative, the per-pixel tests decide
FOV_MARGIN = 0.3  # x/z, y/z clamped to the image plus 30% of the half field of view (gsplat)
