"""Fine registration: photometric + geometric refinement of the pose on SE(3) (paper Sec. 3.2, A.1).

    L_total = L_geo + lambda_p * L_photo                                       (eq. 11)
    L_photo = sum_i w_i || f(G_src, C) - f(G_tgt, C) ||^2, w_i = exp(-gamma_d d_i)  (eq. 10)

Both clouds' Gaussians are rendered from the same virtual cameras ``C`` (:mod:`gegs.render.cameras`)
with the differentiable rasterizer (:func:`gegs.render.rasterize`); the source is moved by the current
pose. The pose is updated by left-perturbation twists ``T <- exp(xi^) T`` (eq. 12, 17) with
Levenberg-Marquardt on the 6 parameters (or, ``solver='adam'``, gradient descent as A.1 reads).

Which Gaussians each term uses:

- ``L_geo``: point-to-plane distances on mutual nearest neighbours between the *dense* points
  (grid-subsampled per level; the last level at ``levels[-1]``, 2 cm by default: 1 cm is the polish's), normals of the
  target. This is what makes the result precise.
- ``L_photo``: the first level renders the coarse stage's *superpoint* Gaussians (eq. 4), the others a
  *dense* set, one flat Gaussian per point of the level (std ``0.6 v`` in-plane, ``0.1 v`` along the
  normal), at least ``render_voxel_min`` apart. Superpoint Gaussians are too blurry to be precise but
  widen the basin; dense ones are sharp. By default (``photo_levels='all_but_last'``) the last level
  has no photometric term, and ``photometric='auto'`` uses it only where geometry is degenerate.

The modules, one job each (the readings of the paper's gaps are in each one's docstring):

=====================  ==========================================================================
``levels``             the coarse-to-fine schedule: per-level points, normals, KD-trees, Gaussians
``render``             renders of a level's Gaussians; the source render set cropped to the target
``geometric``          ``L_geo``: point-to-plane on (mutual) nearest neighbours, Huber-weighted
``photometric``        ``L_photo`` (eq. 10) and its direct-alignment Jacobian (eq. 12-17); the
                       autograd form through the rasterizer's backward (check, Adam)
``color_correction``   per-view, per-channel exposure ``a I + b`` of the source render
``_photo_kernel``      the photometric normal equations in one Numba pass over the pixels
``objective``          ``L_total`` (eq. 11) and its normal equations at a pose, remembered per pose
``solvers``            one level of Levenberg-Marquardt or of Adam
``conditioning``       the degeneracy test behind ``photometric='auto'``
``view_renderer``      renders of every iteration from fixed views, for the viewers
``orchestrate``        :func:`refine`: the levels in order, and the keep-the-start rule
=====================  ==========================================================================

The typed records (:class:`FineIteration`, :class:`FineResult`) stay in
:mod:`gegs.registration.fine_records`: the pipeline imports them on the FPFH-only path, and importing a
module of this package would import torch and the rasterizer.

Every name below was importable from the single-module ``gegs.registration.fine`` and still is, but
``Recorder`` (it recorded nothing), now :class:`ViewRenderer`.
"""

# the names with a leading underscore are package-private helpers, still reachable as ``fine._name`` as
# before the split: tests and benchmarks call some (``_render``, ``_near_target``, ``_photo_weights``),
# config docs cite others (``fine._photo_color``)
from gegs.registration.fine.color_correction import exposure
from gegs.registration.fine.conditioning import degeneracy
from gegs.registration.fine.geometric import geometric_terms
from gegs.registration.fine.levels import Level, _as_render_set, build_levels, point_gaussians  # noqa: F401
from gegs.registration.fine.objective import _evaluate, _memo  # noqa: F401
from gegs.registration.fine.orchestrate import FineRefiner, _judge, refine  # noqa: F401
from gegs.registration.fine.photometric import (  # noqa: F401
    _photo_loss_torch,
    _photo_weights,
    _twist_matrix,
    photometric_gradient_autograd,
    photometric_terms,
)
from gegs.registration.fine.render import _near_target, _photo_color, _render, target_render  # noqa: F401
from gegs.registration.fine.solvers import adam_level, lm_level
from gegs.registration.fine.solvers import adam_steps as _adam_level  # noqa: F401
from gegs.registration.fine.view_renderer import ViewRenderer
from gegs.registration.fine_records import FineIteration, FineResult


def __getattr__(name: str):
    # the Numba kernel is imported when first asked for, not with the package (issue #22: a fine stage
    # that never renders never imports Numba)
    if name == "photometric_normal_equations":
        from gegs.registration.fine._photo_kernel import photometric_normal_equations

        return photometric_normal_equations
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "FineIteration", "FineRefiner", "FineResult", "Level", "ViewRenderer", "adam_level", "build_levels", "degeneracy", "exposure",
    "geometric_terms", "lm_level", "photometric_gradient_autograd", "photometric_normal_equations",
    "photometric_terms", "point_gaussians", "refine", "target_render",
]
