"""The viser scene of a job: an observer of pipeline events (in-process), one viser server per job.

A server starts in ~30 ms; :class:`SceneManager` keeps the scenes of running jobs and the most recent
finished ones, and rebuilds an evicted or pre-restart scene from the job's ``events.jsonl``.

Scene tree (the world frame is the target's frame)::

    /tgt/cloud  /tgt/gaussians          the target cloud and its superpoint Gaussians (splats, made when
                                        their layer is first turned on)
    /src                                a frame holding the source pose of the selected step
    /src/cloud  /src/gaussians          the source cloud and Gaussians in the *source* frame (never re-sent)
    /gt_ghost                           the source at its ground-truth pose (when known)
    /matches/superpoint  /matches/point correspondences; green/red by ground truth, else a score ramp
    /attention/{lines,keys}             the picked superpoint's keys in the chosen map (color ~ weight:
                                        red strongest, yellow weakest, over this query's own range)
    /cameras/view{k}                    the fixed render views, showing the selected step's source render

GUI: a "Step" slider over the pose history [input, coarse (estimator), coarse (Gaussian registration),
fine iteration 1..N, final] that moves ``/src`` and swaps the renders without re-sending any cloud; the
loss plot (x = fine iteration); color modes and layer toggles; attention picking (a number, or click near
a superpoint).

Modules: :mod:`~app.scene.history` (the steps, no viser), :mod:`~app.scene.residual` (residual
analytics, no viser), :mod:`~app.scene.layers` (what is drawn), :mod:`~app.scene.panels` (the GUI),
:mod:`~app.scene.job_scene` (:class:`JobScene`), :mod:`~app.scene.manager` (:class:`SceneManager`).
"""

from app.scene.history import Step, StepHistory
from app.scene.job_scene import MAX_POINTS, JobScene
from app.scene.layers import COLOR_KEYS, COLOR_MODES, FLAT, GHOST, LAYERS, MATCH_FILTERS, TOP_K, TOP_N
from app.scene.manager import SceneManager
from app.scene.panels import DIFF_GAIN, render_pane
from app.scene.residual import RESIDUAL_BINS_CM, Residual, residual

__all__ = ["COLOR_KEYS", "COLOR_MODES", "DIFF_GAIN", "FLAT", "GHOST", "LAYERS", "MATCH_FILTERS", "MAX_POINTS",
           "RESIDUAL_BINS_CM", "TOP_K", "TOP_N", "JobScene", "Residual", "SceneManager", "Step", "StepHistory",
           "render_pane", "residual"]
