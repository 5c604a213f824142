"""Differentiable 3D Gaussian splatting for the fine (photometric) registration stage.

``rasterize(means, covariances, colors, opacities, viewmats, Ks, width, height)`` -> ``RenderOutput``
(rgb, alpha, expected depth), with Numba (CPU default), pure-torch, gsplat (CUDA) and dense (test
oracle) backends behind one API; see :mod:`gegs.render.rasterize`.
"""

from gegs.render.rasterize import BACKENDS, RenderOutput, rasterize

__all__ = ["BACKENDS", "RenderOutput", "rasterize"]
