"""The orchestrator: the stages of the paper's Fig. 2 in order, each emitting a typed event.

    pair -> superpoints + Gaussians (eq. 4)          SuperpointGaussians x2
         -> superpoint / point matching               Correspondences, Attention
         -> robust hypothesis (LGR | RANSAC)          CoarsePose(method='lgr'|'ransac')
            (success gate; learned evidence too thin -> the FPFH matcher tries, ``matcher_fallback``)
         -> Gaussian superpoint registration (6-9)    CoarsePose(method='gaussian', kept=...)
         -> fine refinement (eq. 10-17, optional)     RenderViews (with record_renders), RefineStep x iterations
            (then the 1 cm colored-ICP polish, ``fine.polish``, kept or not: details.fine.polish)
         -> RegistrationResult                        Finished | Failed

Inference never reads ``pair.T_gt``; when it is known, the result carries metrics and the
correspondence events carry inlier masks (for the viewers), computed after the fact.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gegs import metrics
from gegs.config import RegistrationConfig
from gegs.errors import ConfigError, GegsError
from gegs.events import (
    Attention,
    CoarsePose,
    Correspondences,
    Dispatcher,
    Failed,
    Finished,
    Observer,
    PairLoaded,
    RefineStep,
    RenderViews,
    SuperpointGaussians,
)
from gegs.geometry.se3 import apply, displacement_rms
from gegs.registration.estimators import Estimate, Estimator
from gegs.registration.fine_records import FineIteration
from gegs.registration.gate import SuccessGate, Verdict
from gegs.registration.gaussian_reg import GaussianRefinement, GaussianRefiner
from gegs.registration.matching import FPFHMatcher
from gegs.registration.polish import Polish
from gegs.registration.superpoints import SuperpointCloud, Superpoints
from gegs.registration.verify import OverlapVerifier
from gegs.registration.visibility import FreeSpace
from gegs.types import Pair

FITNESS_VOXELS = 2.0
"""Default ``max_correspondence_distance`` of ``fitness``/``inlier_rmse``, in ``config.preprocess.voxel``."""


class Cancelled(GegsError):
    """The run was cancelled by its caller."""


@dataclass
class RegistrationResult:
    """What a run produced: the one result type of the pipeline, the CLI, the app, the bench and the
    Python API. ``transform`` maps src into tgt's frame.

    Open3D's names are here too, so code written for ``open3d.pipelines.registration.RegistrationResult``
    reads it unchanged: ``transformation`` (the same array as ``transform``), ``fitness`` (fraction of
    source points with a target point within ``max_correspondence_distance`` once moved by
    ``transform``) and ``inlier_rmse`` (RMS distance over those), as Open3D's ``evaluate_registration``
    defines them, on the clouds as passed."""

    transform: np.ndarray
    coarse_transform: np.ndarray
    success: bool
    reason: str
    n_inliers: int
    inlier_ratio: float
    method: str
    timings: dict[str, float] = field(default_factory=dict)
    iterations: list[FineIteration] = field(default_factory=list)  # the fine stage's, in order
    metrics: dict[str, Any] = field(default_factory=dict)
    details: dict[str, Any] = field(default_factory=dict)
    fitness: float = 0.0
    inlier_rmse: float = 0.0
    max_correspondence_distance: float = 0.0
    # P(the pose is correct: RRE < 15 deg, RTE < 30 cm), calibrated (gegs.registration.confidence); None
    # when no coarse stage ran (a start pose was given) or under estimator.gate = 'thresholds'
    confidence: float | None = None
    # 'registered' (success) / 'uncertain' (not trusted, refined anyway: the confidence did not rule it
    # out) / 'not registered'; the one rule is gegs.registration.gate.Verdict.outcome
    outcome: str = ""

    @property
    def transformation(self) -> np.ndarray:
        """Open3D's name for :attr:`transform` (4x4 float64, maps source into target's frame)."""
        return self.transform

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["transform"] = np.asarray(self.transform).tolist()
        d["coarse_transform"] = np.asarray(self.coarse_transform).tolist()
        return d


def check_device(device: str) -> None:
    """A clear error for a device this machine does not have (instead of a failure mid-run)."""
    if device == "cpu":  # always there; and importing torch (1.3 s) is not needed for the fpfh coarse stage
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as e:
        raise ConfigError(f"config device: {device!r} is not a torch device ({e})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"config device: {device!r} requested but this machine has no CUDA device "
                          f"(torch {torch.__version__}); use --device cpu")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"config device: {device!r}: only cpu and cuda are supported")


def check_config(config: RegistrationConfig) -> RegistrationConfig:
    """Everything that can be said about ``config`` without running anything: field values, the
    device, a named weights file. Cheap (no imports, no warm-up), so a server can answer a bad
    request at once; :class:`Pipeline` calls it too. Raises ``ConfigError``."""
    cfg = config.validate()
    check_device(cfg.device)
    if cfg.matcher == "learned" and cfg.model.weights and not Path(cfg.model.weights).is_file():
        raise ConfigError(f"config model.weights: {cfg.model.weights!r}: no such checkpoint file")
    e = cfg.estimator
    if e.gate == "confidence" and e.confidence_model and not Path(e.confidence_model).is_file():
        raise ConfigError(f"config estimator.confidence_model: {e.confidence_model!r}: no such calibration file")
    return cfg


def make_matcher(cfg: RegistrationConfig):
    """Stage 2 of Fig. 2 from its config block: the training-free or the learned matcher (both
    :class:`~gegs.registration.matching.Matcher`)."""
    if cfg.matcher == "fpfh":
        return FPFHMatcher(cfg.fpfh)
    if cfg.matcher == "learned":
        from gegs.registration.learned import LearnedMatcher

        return LearnedMatcher(cfg.model, cfg.superpoints.voxel, cfg.device)
    raise ConfigError(f"unknown matcher {cfg.matcher!r} (expected fpfh or learned)")


@dataclass
class Coarse:
    """What stages 1-4 hand on: the pair's superpoint clouds (None when the start pose was given), the
    matches and estimate that won, the gate's verdict, which matcher produced them, and the pose after
    the Gaussian registration (``T``; ``gaussian``: what that stage did, None when it did not run)."""

    src: SuperpointCloud | None
    tgt: SuperpointCloud | None
    matches: Any
    estimate: Estimate | None
    verdict: Verdict
    matcher: str
    T: np.ndarray
    gaussian: GaussianRefinement | None = None
    verify: OverlapVerifier | None = None  # the estimator's overlap judge (the refined pose is read with it too)
    free_space: FreeSpace | None = None  # the pair's free-space check, where it applies (read again at the refined pose)


class Pipeline:
    """Runs registrations with one config. Built once: every stage is an object made from its config
    block here (weights load, kernels warm up), then ``run`` as often as needed, from several threads at
    once: a run's state lives in the run, and observers can be given per run (``run(pair,
    observers=[...])``) on top of the pipeline's own, so a server keeps one pipeline per config instead
    of building one per job."""

    def __init__(self, config: RegistrationConfig | None = None, observers: list[Observer] | tuple = (), *,
                 warm: bool = True) -> None:
        """``warm``: load everything a run may use before the first run, the renderer's Numba kernels
        included, so that no stage timing ever holds a one-time load (servers, benchmarks). ``False``:
        only what every run uses (a one-shot ``gegs register``): the kernels load inside the fine time
        of the first run that renders (``photometric='auto'`` renders on degenerate geometry only;
        ~0.4 s from the on-disk cache), and a pair that never renders never imports Numba."""
        self.config = cfg = check_config(config or RegistrationConfig())
        self.emit = Dispatcher(observers)  # the pipeline's own observers (every run); add() more
        from gegs.warmup import warm_up

        t0 = time.perf_counter()
        self.superpoints = Superpoints(cfg.preprocess, cfg.superpoints)             # 1. eq. 4
        self.matcher = make_matcher(cfg)                                            # 2. (weights load here)
        self.fallback = FPFHMatcher(cfg.fpfh) if cfg.matcher == "learned" and cfg.matcher_fallback else None
        self.estimator = Estimator(cfg.estimator, cfg.coarse)                       # 3. LGR | RANSAC
        self.gate = SuccessGate(cfg.estimator, cfg.preprocess.voxel)
        self.gaussian = (GaussianRefiner(cfg.gaussian_registration, cfg.superpoints.voxel, cfg.preprocess.voxel)
                         if cfg.gaussian_registration.enabled else None)            # 4. eq. 6-9
        self.fine = None
        if cfg.fine.enabled:                                                        # 5. eq. 10-17
            from gegs.registration.fine import FineRefiner  # torch and the rasterizer: only when it runs

            self.fine = FineRefiner(dataclasses.replace(cfg.fine, device=cfg.device))
        self.polish = Polish(cfg.fine)
        renders = warm or cfg.fine.photometric == "on" or cfg.fine.record_renders  # sure to render: load now
        self._startup = time.perf_counter() - t0 + warm_up(cfg.fine.enabled, cfg.device, render=renders)
        self._startup_lock = threading.Lock()

    def run(self, pair: Pair, *, init: np.ndarray | None = None, run_id: str | None = None,
            cancel: threading.Event | None = None, observers: list[Observer] | tuple = (),
            max_correspondence_distance: float | None = None, fitness_points: tuple | None = None
            ) -> RegistrationResult:
        """Register ``pair.src`` onto ``pair.tgt``. Emits Finished on a result (even an unsuccessful
        one) and Failed (then re-raises) on bad input, cancellation or a bug, to the pipeline's
        observers and to this run's ``observers``.

        ``fitness``/``inlier_rmse`` (Open3D's definitions) are computed at ``max_correspondence_distance``
        (default :data:`FITNESS_VOXELS` x ``preprocess.voxel``) on ``fitness_points`` (the (src, tgt)
        positions as the caller holds them; default the pair's)."""
        rid = run_id or uuid.uuid4().hex[:12]
        emit = self.emit if not observers else _Both(self.emit, Dispatcher(observers))
        run = _Run(rid, emit, cancel)
        try:
            result = self._run(pair, init, run)
            self._evaluate(result, pair, max_correspondence_distance, fitness_points)
        except Cancelled as e:
            emit(Failed(run_id=rid, error=str(e) or "cancelled", kind="cancelled"))
            raise
        except GegsError as e:
            emit(Failed(run_id=rid, error=str(e), kind="input"))
            raise
        except Exception as e:
            emit(Failed(run_id=rid, error=f"{type(e).__name__}: {e}", kind="internal"))
            raise
        emit(Finished(run_id=rid, result=result))
        return result

    # -------------------------------------------------------------------------------------------
    def _run(self, pair: Pair, init, run: _Run) -> RegistrationResult:
        """Fig. 2, in order."""
        run.emit(PairLoaded(run_id=run.id, name=pair.name, src_xyz=pair.src.xyz, src_rgb=pair.src.colors_or_grey(),
                            tgt_xyz=pair.tgt.xyz, tgt_rgb=pair.tgt.colors_or_grey(), T_gt=pair.T_gt))
        if self.config.coarse == "none":
            coarse = self._given(init)
        else:
            src, tgt = self._superpoints(pair, run)                          # 1. superpoint Gaussians (eq. 4)
            coarse = self._coarse(pair, src, tgt, run)                      # 2-3. matching, hypothesis, gate
            coarse = self._gaussian_registration(coarse, run)               # 4. eq. 6-9
        result = self._result(coarse, run)
        if self.fine is not None and coarse.verdict.run_fine:               # 5. fine (eq. 10-17), then polish
            self._fine(pair, result, coarse, run)
        run.timings["total"] = time.perf_counter() - run.t_start
        self._startup_timing(run.timings)
        self._with_metrics(result, pair)
        if pair.T_gt is not None and coarse.src is not None:  # after the timings: metrics are not the pipeline's work
            result.metrics.update(self._match_metrics(pair, coarse.src, coarse.tgt, coarse.matches))
        return result

    def _given(self, init) -> Coarse:
        if init is None:
            raise ConfigError("coarse 'none' needs a start pose (init)")
        T = np.asarray(init, dtype=np.float64)
        return Coarse(None, None, None, None, Verdict(True, "coarse stage skipped; start pose given", 0), "init", T)

    def _superpoints(self, pair: Pair, run: _Run) -> tuple[SuperpointCloud, SuperpointCloud]:
        sides = []
        for side, cloud in (("src", pair.src), ("tgt", pair.tgt)):
            sc = self.superpoints(cloud)
            g = sc.gaussians
            run.emit(SuperpointGaussians(run_id=run.id, side=side, means=g.means, covariances=g.covariances,
                                         rgb=g.rgb, opacity=g.opacity))
            run.check()
            sides.append(sc)
        run.lap("superpoints")
        return sides[0], sides[1]

    def _coarse(self, pair: Pair, src: SuperpointCloud, tgt: SuperpointCloud, run: _Run) -> Coarse:
        """Matches -> hypothesis -> verdict; when the learned matcher's evidence is too thin, the
        training-free matcher tries (``matcher_fallback``) and is kept if it passes."""
        e = self.config.estimator
        verify = OverlapVerifier(src.xyz, tgt.xyz, cell=e.verify_cell) if e.verify_cell > 0 else None
        free = FreeSpace.of(pair, e.free_space)  # on the pair's clouds as given: what the calibration read
        used = self.config.matcher
        m, est, verdict = self._match(self.matcher, used, src, tgt, verify, run, free)
        if not verdict.ok and self.fallback is not None:
            run.check()
            m2, est2, v2 = self._match(self.fallback, "fpfh", src, tgt, verify, run, free)
            if v2.ok:
                m, est, used = m2, est2, "fpfh"
                verdict = dataclasses.replace(
                    v2, reason=f"{v2.reason} (training-free matcher; the learned one: {verdict.reason})")
        self._emit_matches(run.emit, run.id, pair, src, tgt, m)
        run.emit(CoarsePose(run_id=run.id, T=est.T, method=est.method, n_inliers=est.n_inliers,
                            inlier_ratio=est.inlier_ratio))
        run.check()
        return Coarse(src, tgt, m, est, verdict, used, est.T, verify=verify, free_space=free)

    def _match(self, matcher, name: str, src: SuperpointCloud, tgt: SuperpointCloud, verify, run: _Run,
               free_space=None):
        """One matcher's correspondences, the estimator's pose on them and the gate's verdict (``name``:
        the matcher's, for its calibration)."""
        m = matcher(src, tgt)
        run.lap("matching")
        est = self.estimator(m, verify)
        verdict = self.gate(est, m, src, tgt, name, free_space)  # KD-tree queries: counted with the estimator
        run.lap("estimator")
        return m, est, verdict

    def _gaussian_registration(self, c: Coarse, run: _Run) -> Coarse:
        if self.gaussian is None or c.estimate.n_inliers < 3:
            return c
        g = self.gaussian(c.src, c.tgt, c.estimate.T)
        run.emit(CoarsePose(run_id=run.id, T=g.T, method="gaussian", n_inliers=c.estimate.n_inliers,
                            inlier_ratio=c.estimate.inlier_ratio, kept=g.kept))
        run.lap("gaussian_registration")
        return dataclasses.replace(c, T=g.T, gaussian=g)

    def _result(self, c: Coarse, run: _Run) -> RegistrationResult:
        if c.estimate is None:  # the start pose was given
            return RegistrationResult(c.T, c.T, True, c.verdict.reason, 0, 0.0, "init", run.timings,
                                      outcome=c.verdict.outcome)
        est, m = c.estimate, c.matches
        details: dict[str, Any] = {"matcher": c.matcher, "n_superpoints": [len(c.src.superpoints), len(c.tgt.superpoints)],
                                   "n_superpoint_matches": len(m.sp_src), "n_point_matches": len(m),
                                   "n_hypotheses": est.n_hypotheses, "overlap_score": est.overlap,
                                   "inlier_patches": c.verdict.patches}
        if c.verdict.evidence is not None:
            details["evidence"] = c.verdict.evidence.to_json()
        if c.gaussian is not None:
            details["gaussian_registration"] = c.gaussian.details()
        return RegistrationResult(c.T, c.T, c.verdict.ok, c.verdict.reason, est.n_inliers, est.inlier_ratio,
                                  est.method, run.timings, [], {}, details, confidence=c.verdict.confidence,
                                  outcome=c.verdict.outcome)

    def take_startup(self) -> float:
        """Claim the one-time set-up cost (seconds) so that no run reports it: a server that builds its
        pipeline before it says "ready" paid it at start-up, not in the first job (issue #22)."""
        with self._startup_lock:
            s, self._startup = self._startup, 0.0
        return s

    def _startup_timing(self, timings: dict[str, float]) -> None:
        """``timings["startup"]``: the one-time set-up (imports, weights, kernel loads) this pipeline did
        before its first run, outside ``total``; 0 on later runs."""
        with self._startup_lock:  # exactly one run reports it, also when runs start together
            timings["startup"], self._startup = self._startup, 0.0

    def _emit_matches(self, emit, rid: str, pair: Pair, src: SuperpointCloud, tgt: SuperpointCloud, m) -> None:
        """Correspondences (superpoint, point) and the descriptor-similarity Attention event. With
        ground truth, inlier masks for the viewers; nothing in the pipeline reads them."""
        gt = pair.T_gt
        sp_inl = pt_inl = None
        if gt is not None:
            sp_inl = _residual(gt, src.superpoints[m.sp_src], tgt.superpoints[m.sp_tgt]) < self.config.superpoints.voxel
            pt_inl = _residual(gt, m.src_xyz, m.tgt_xyz) < metrics.IR_THRESHOLD
        emit(Correspondences(run_id=rid, kind="superpoint", src_idx=m.sp_src, tgt_idx=m.sp_tgt,
                             scores=m.sp_scores, src_xyz=src.superpoints[m.sp_src],
                             tgt_xyz=tgt.superpoints[m.sp_tgt], inlier_mask=sp_inl))
        emit(Attention(run_id=rid, layer=0, kind="match" if m.attention else "descriptor", side="src",
                       query_idx=np.arange(len(m.sim_topk_idx)), key_idx=m.sim_topk_idx, weights=m.sim_topk))
        for layer, kind, side, key_idx, weights in m.attention:  # the learned network's self/cross layers
            emit(Attention(run_id=rid, layer=layer, kind=kind, side=side, query_idx=np.arange(len(key_idx)),
                           key_idx=key_idx, weights=weights))
        emit(Correspondences(run_id=rid, kind="point", src_idx=m.src_idx, tgt_idx=m.tgt_idx, scores=m.scores,
                             src_xyz=m.src_xyz, tgt_xyz=m.tgt_xyz, inlier_mask=pt_inl))

    def _fine(self, pair: Pair, result: RegistrationResult, c: Coarse, run: _Run) -> None:
        """The fine stage from ``result.transform`` (one RefineStep event per iteration), then the polish."""
        t0 = time.perf_counter()

        def on_step(it: FineIteration, images):
            run.emit(RefineStep(run_id=run.id, iteration=it.iteration, T=np.asarray(it.T), loss_photo=it.loss_photo,
                                loss_geo=it.loss_geo, loss_total=it.loss_total, renders=images, level=it.level,
                                voxel=it.voxel, photometric=bool(it.n_pix)))

        def on_views(v) -> None:
            run.emit(RenderViews(run_id=run.id, names=tuple(f"view{k}" for k in range(len(v.viewmats))),
                                 viewmats=np.asarray(v.viewmats), Ks=np.asarray(v.Ks), width=int(v.width),
                                 height=int(v.height)))

        superpoints = (c.src.gaussians, c.tgt.gaussians) if c.src is not None else None
        fr = self.fine(pair, result.transform, superpoints=superpoints, on_step=on_step,
                       should_stop=(lambda: run.cancel.is_set()) if run.cancel is not None else None, on_views=on_views)
        run.check()
        result.transform = fr.T
        result.iterations = fr.iterations
        result.details["fine"] = {"converged": fr.converged, "reason": fr.reason, "loss_start": fr.loss_start,
                                  "loss_final": fr.loss_final, "n_iterations": len(fr.iterations),
                                  "photometric": fr.photometric, "degeneracy": fr.degeneracy}
        po = self.polish(pair, fr.T)
        if po is not None:
            result.transform = po.T
            result.details["fine"]["polish"] = {k: v for k, v in asdict(po).items() if k not in ("T", "T_candidate")}
        self._keep_the_matches(result, c)
        self._judge_the_refined_pose(result, c)
        run.timings["fine"] = time.perf_counter() - t0

    def _judge_the_refined_pose(self, result: RegistrationResult, c: Coarse) -> None:
        """The gate's evidence read again at the fine stage's pose (``details.evidence_final``); where the
        calibration has a model for it, the result's confidence and outcome are its (the coarse one stays
        in ``details.coarse_confidence``): refinement can raise a rough correct pose and lower one that
        stays loose."""
        if c.estimate is None or self.gate.model is None:
            return
        v = self.gate.final(result.transform, c.estimate, c.matches, c.src, c.tgt, c.matcher,
                            self.config.estimator.inlier_threshold, c.verify, c.free_space)
        result.details["evidence_final"] = v.evidence.to_json()
        if v.confidence is not None:
            result.details["coarse_confidence"] = result.confidence
            result.success, result.reason, result.confidence, result.outcome = v.ok, v.reason, v.confidence, v.outcome

    def _keep_the_matches(self, result: RegistrationResult, c: Coarse) -> None:
        """The fine stage refines; it may not leave the pose the matches support. Where the refined pose
        moves the coarse inliers (RMS) farther than the estimator's inlier distance, it has slid off (at
        low overlap a wall or a counter lets the geometric loss slide: measured, 7-Scenes 300 -> 400 at
        29% overlap, a 5 cm coarse pose slid to 49 cm with a lower fine-stage loss), and the coarse
        pose is kept. A start pose given by hand has no matches: nothing to check."""
        est = c.estimate
        if est is None or not np.any(est.inliers):
            return
        P = np.asarray(c.matches.src_xyz, dtype=np.float64)[np.asarray(est.inliers, bool)]
        moved = displacement_rms(result.transform, result.coarse_transform, P)
        tau = self.config.estimator.inlier_threshold
        fine = result.details.setdefault("fine", {})
        fine["inliers_moved_m"] = moved
        if moved > tau:
            result.transform = np.asarray(result.coarse_transform, dtype=np.float64).copy()
            fine["kept_coarse"] = (f"the refined pose moved the {len(P)} coarse inliers {100 * moved:.0f} cm (RMS), "
                                   f"more than the inlier distance ({100 * tau:.0f} cm): the coarse pose kept")

    def _evaluate(self, result: RegistrationResult, pair: Pair, distance: float | None, points) -> None:
        """Open3D's ``fitness`` / ``inlier_rmse`` of the final pose (no ground truth needed)."""
        d = FITNESS_VOXELS * float(self.config.preprocess.voxel) if distance is None else float(distance)
        P, Q = points if points is not None else (pair.src.xyz, pair.tgt.xyz)
        result.fitness, result.inlier_rmse = metrics.fitness(P, Q, result.transform, d)
        result.max_correspondence_distance = d

    @staticmethod
    def _match_metrics(pair: Pair, src: SuperpointCloud, tgt: SuperpointCloud, m) -> dict[str, float]:
        """With ground truth: IR (eq. 25) of the point correspondences and PIR (eq. 29) of the superpoint
        matches, on the method's own correspondences (computed after the fact; nothing reads them)."""
        pa, pb = src.partition, tgt.partition
        patches = ([row[k] for row, k in zip(pa.patches, pa.mask)], [row[k] for row, k in zip(pb.patches, pb.mask)])
        return {"inlier_ratio": metrics.inlier_ratio(m.src_xyz, m.tgt_xyz, pair.T_gt),
                "patch_inlier_ratio": metrics.patch_inlier_ratio(src.xyz, tgt.xyz, *patches,
                                                                 np.stack([m.sp_src, m.sp_tgt], 1), pair.T_gt),
                "n_correspondences": int(len(m.src_xyz)), "n_superpoint_matches": int(len(m.sp_src))}

    @staticmethod
    def _with_metrics(result: RegistrationResult, pair: Pair) -> RegistrationResult:
        if pair.T_gt is not None:
            result.metrics = metrics.evaluate_pose(result.transform, pair.T_gt, pair.src.xyz, pair.tgt.xyz).to_dict()
            result.metrics["coarse"] = metrics.evaluate_pose(result.coarse_transform, pair.T_gt).to_dict()
        return result


class _Run:
    """One run's state: its id, observers, cancel flag and stage timings (``lap``)."""

    def __init__(self, rid: str, emit, cancel: threading.Event | None) -> None:
        self.id, self.emit, self.cancel = rid, emit, cancel
        self.timings: dict[str, float] = {}
        self.t_start = self._t = time.perf_counter()

    def check(self) -> None:
        if self.cancel is not None and self.cancel.is_set():
            raise Cancelled(getattr(self.cancel, "reason", None) or "cancelled")

    def lap(self, name: str) -> None:
        """Add the time since the previous lap to ``timings[name]``."""
        t = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + (t - self._t)
        self._t = t


def register(pair: Pair, config: RegistrationConfig | None = None, observers=(), **kw) -> RegistrationResult:
    """One-shot convenience: ``Pipeline(config, observers, warm=False).run(pair, **kw)`` (one run: only
    what it uses is loaded; keep a :class:`Pipeline` to register many pairs)."""
    return Pipeline(config, observers, warm=False).run(pair, **kw)


class _Both:
    """The pipeline's observers, then a run's own."""

    def __init__(self, *dispatchers: Dispatcher) -> None:
        self.dispatchers = dispatchers

    def __call__(self, event) -> None:
        for d in self.dispatchers:
            d(event)


def _residual(T, P, Q):
    T = np.asarray(T, dtype=np.float64)
    return np.linalg.norm(apply(T, np.asarray(P, dtype=np.float64)) - Q, axis=1)
