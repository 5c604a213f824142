"""Every default of the pipeline in one place, with the paper's ranges.

``RegistrationConfig`` is a tree of small dataclasses, one per stage. A field's metadata may carry
``range=(lo, hi)`` (the paper's stated range where it gives one) and ``choices``; :meth:`validate`
checks them and raises :class:`~gegs.errors.ConfigError` naming the field. ``from_dict`` / ``to_dict``
round-trip through JSON (the app's job config and ``gegs register --config``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from gegs.errors import ConfigError, clip_token


def _f(default: Any, *, range: tuple[float, float] | None = None, choices: tuple | None = None, doc: str = "",
       max_len: int | None = None):
    """A field with its doc and bounds: ``range`` (for a list: of each element), ``choices``, and for a
    list ``max_len``. Every number a client can set is bounded (``tests/test_config.py`` checks it):
    the app runs configs it receives over HTTP."""
    meta: dict[str, Any] = {"doc": doc}
    if range is not None:
        meta["range"] = range
    if max_len is not None:
        meta["max_len"] = max_len
    if choices is not None:
        meta["choices"] = choices
    return field(default=default, metadata=meta)


@dataclass
class PreprocessConfig:
    """Input conditioning shared by every stage."""

    voxel: float = _f(0.025, range=(0.005, 1.0), doc="dense level: grid-subsampling voxel (m); 3DMatch uses 2.5 cm")
    max_points: int = _f(100_000, range=(100, 5_000_000), doc="random cap after subsampling (deterministic seed)")


@dataclass
class SuperpointConfig:
    """Superpoints (the coarsest grid level) and their Gaussians, eq. 4."""

    voxel: float = _f(0.15, range=(0.02, 5.0), doc="superpoint grid voxel (m)")
    patch_size: int = _f(64, range=(4, 512), doc="cap on points per superpoint patch (nearest kept)")
    normal_lambda: float = _f(0.05, range=(0.01, 0.1), doc="lambda of eq. 4: strength of the n n^T term")
    lambda_mode: str = _f("relative", choices=("relative", "absolute"),
                          doc="eq. 4 reading: lambda times the patch's mean variance (default) or in m^2 as printed")
    min_scale: float = _f(1e-3, range=(1e-6, 0.1), doc="floor on Gaussian std-devs (m) so flat patches stay invertible")


@dataclass
class FPFHMatcherConfig:
    """The training-free matcher (``--matcher fpfh``): FPFH + color descriptors."""

    voxel: float = _f(0.06, range=(0.01, 1.0),
                      doc="descriptor level voxel (m); Open3D's tutorial uses 5 cm, 6 cm is ~1.5x faster at the same RR here")
    normal_radius: float = _f(2.0, range=(1.0, 5.0), doc="normal radius, in voxels")
    feature_radius: float = _f(5.0, range=(2.0, 10.0), doc="FPFH radius, in voxels")
    color_bins: int = _f(6, range=(0, 32), doc="bins per HSV channel of the color histogram (0 = geometry only)")
    color_weight: float = _f(0.6, range=(0.0, 10.0), doc="weight of the color block against FPFH (both L2-normalized)")
    superpoint_top_k: int = _f(3, range=(1, 32), doc="candidate target superpoints kept per source superpoint")
    max_superpoint_matches: int = _f(256, range=(8, 4096), doc="superpoint correspondences kept, best score first")
    dual_softmax_temperature: float = _f(0.1, range=(0.01, 1.0), doc="temperature of the dual-softmax scores")
    global_matches: bool = _f(True, doc="also keep global mutual-NN point matches (group -1) beside the patch matches")


@dataclass
class EstimatorConfig:
    """Robust pose hypotheses from correspondences (which estimator: ``RegistrationConfig.coarse``)."""

    inlier_threshold: float = _f(0.1, range=(0.01, 1.0), doc="point inlier distance (m) for hypothesis scoring")
    refine_iterations: int = _f(5, range=(0, 50), doc="LGR global refinement rounds on the inliers")
    compatibility_seeds: int = _f(300, range=(0, 2000), doc="LGR: extra local hypotheses from spatial compatibility")
    verify_cell: float = _f(0.03, range=(0.0, 1.0), doc="rank hypotheses by the overlap they create at this cell size (m); 0 = by correspondences")
    agreement_weight: float = _f(0.3, range=(0.0, 2.0), doc="hypothesis rank = overlap * agreement^w (0: overlap alone)")
    ransac_iterations: int = _f(50_000, range=(100, 1_000_000), doc="RANSAC samples (the paper's RANSAC-50k)")
    # success: a calibrated confidence (gegs/registration/confidence.py; the thresholds below are what
    # benchmarks/success_gate.py chose on its calibration split, recorded in gegs/weights/confidence.json)
    gate: str = _f("confidence", choices=("confidence", "thresholds"),
                   doc="success rule: a calibrated P(pose correct) >= min_confidence, or the fixed thresholds below")
    min_confidence: float = _f(0.75, range=(0.0, 1.0), doc="success = confidence >= this (after the fine stage when the calibration reads its pose)")
    fine_min_confidence: float = _f(0.30, range=(0.0, 1.0),
                                    doc="the fine stage refines every pose whose confidence is at least this")
    confidence_model: str = _f("", doc="a calibration file of your own (benchmarks/success_gate.py --fit); '' = shipped")
    free_space: str = _f("auto", choices=("auto", "camera", "off"),
                         doc="read the free-space evidence (registration/visibility.py: a pose that puts one scan "
                             "where the other camera saw empty space is wrong): 'auto' where both clouds carry "
                             "their viewpoint (RGB-D frames, synthetic scans, pair files that say so); 'camera': "
                             "also take clouds without one as scans in their cameras' frames (camera at the "
                             "origin looking along +z); 'off': never")
    # gate 'thresholds' (the earlier rule; it refuses a correct pose at 10-30% overlap by construction)
    min_inliers: int = _f(12, range=(3, 1000), doc="fewer inliers than this -> success false, 'too few inliers'")
    min_inlier_ratio: float = _f(0.05, range=(0.0, 1.0), doc="... or an inlier fraction below this")
    # The two below are calibrated on 7-Scenes pairs with and without overlap by benchmarks/success_gate.py
    # (both matchers): inliers within one or a few patch pairs agree with *some* pose on unrelated clouds,
    # and walls/floors of unrelated rooms overlap by chance up to ~0.3 at this cell size.
    min_inlier_patches: int = _f(28, range=(0, 1000),
                                 doc="... or inliers from fewer superpoint patch pairs than this (0 = off)")
    min_overlap: float = _f(0.3, range=(0.0, 1.0),
                            doc="... or a pose that puts less than this fraction of the source on the target's "
                                "surface (the verifier's score at verify_cell; 0 = off)")
    seed: int = _f(0, range=(0, 2**31 - 1), doc="random seed of the sampling estimators")


@dataclass
class GaussianRegistrationConfig:
    """Gaussian superpoint registration, eq. 6-9."""

    enabled: bool = _f(True, doc="off = ablation: the coarse pose is the estimator's pose")
    lambda_d: float = _f(0.1, range=(0.05, 0.2), doc="weight of ||Sigma_i - Sigma_j||_F in d_ij")
    gamma: float = _f(2.0, range=(1.0, 3.0), doc="softmax sensitivity of eq. 6")
    distance_scale: str = _f(
        "voxel", choices=("voxel", "metric"),
        doc="eq. 6 reading: 'voxel' measures d_ij in units of the superpoint voxel (gamma in [1,3] is then "
            "meaningful); 'metric' uses metres as written",
    )
    weighting: str = _f(
        "gicp", choices=("isotropic", "literal", "gicp"),
        doc="eq. 7-8 reading: 'gicp' (default) minimizes eq. 7's Mahalanobis objective by Gauss-Newton; "
            "'isotropic' uses eq. 8-9's SVD with scalar weights A_ij * 3 / tr(Sigma_j); 'literal' "
            "H = sum A Sigma_j^-1 a b^T exactly as printed",
    )
    candidates: int = _f(4, range=(1, 64), doc="target Gaussians per source Gaussian in the softmax (nearest)")
    max_iterations: int = _f(10, range=(1, 500), doc="iterations of eq. 6-9")
    tolerance: float = _f(1e-4, range=(0.0, 1.0), doc="stop when the update's rotation (rad) + translation (m) is below")
    max_correction_deg: float = _f(10.0, range=(0.0, 180.0), doc="reject a refinement that rotates the seed more than this")
    judge_tau: float = _f(2.0, range=(0.5, 10.0),
                          doc="keep the refinement when its truncated point-to-plane residual (tau = this x "
                              "preprocess.voxel) is no larger than the seed's (verify.SurfaceResidual)")
    judge_color_tolerance: float = _f(0.02, range=(0.0, 1.0),
                                      doc="... and its color residual at most this fraction above the seed's "
                                          "(point-to-plane is blind to slides along a plane; color is not)")


@dataclass
class FineConfig:
    """Fine registration, eq. 10-17 (``gegs.registration.fine``): photometric + geometric, LM on SE(3)."""

    enabled: bool = _f(True, doc="run the fine stage after a successful coarse one")
    lambda_p: float = _f(0.1, range=(0.1, 1.0), doc="eq. 11 weight of the photometric term")
    gamma_d: float = _f(2.0, range=(1.0, 3.0), doc="eq. 10 depth-gap sensitivity")
    depth_units: str = _f("voxel", choices=("voxel", "metric"), doc="eq. 10 d_i in level voxels (default) or metres")
    color_correction: str = _f("affine", choices=("affine", "gain", "none"),
                               doc="per-view, per-channel exposure correction of the source render")
    solver: str = _f("lm", choices=("lm", "adam"),
                     doc="'lm': Levenberg-Marquardt on the 6 twist parameters; 'adam': gradient descent through "
                         "the rasterizer's backward, as the paper's A.1 describes (slower; for comparison)")
    adam_lr: float = _f(0.05, range=(1e-4, 10.0), doc="Adam learning rate, in level voxels per step")
    adam_steps_per_iteration: int = _f(8, range=(1, 100), doc="Adam steps per LM-iteration budget of a level")
    levels: tuple = _f((0.08, 0.04, 0.02), range=(0.005, 1.0), max_len=6,
                       doc="voxel (m) of each coarse-to-fine level; no 1 cm level: there the point-to-plane optimum "
                           "follows Kinect depth noise (measured from the ground truth: 7-Scenes 8->18 drifts to "
                           "0.09 deg / 0.56 cm at 1 cm, stays at 0.000 deg / 0.09 cm at 2 cm); 1 cm is the polish's")
    iterations: tuple = _f((10, 8, 8), range=(1, 500), max_len=6, doc="LM iterations per level")
    superpoints_first: bool = _f(True, doc="the first level renders the coarse stage's superpoint Gaussians")
    render_voxel_min: float = _f(0.02, range=(0.005, 1.0), doc="dense render Gaussians at least this far apart (m)")
    n_views: int = _f(4, range=(1, 6), doc="virtual cameras")
    render_margin: float = _f(6.0, range=(1.0, 1000.0),
                              doc="source Gaussians farther than this many level voxels from the target at the "
                                  "level's start are not rendered (fine._near_target: why)")
    max_image: int = _f(96, range=(16, 1024), doc="largest rendered image side (px)")
    photo_color: str = _f("normalized", choices=("normalized", "premultiplied"),
                          doc="eq. 10 compares each render's color divided by its opacity (default: a cloud's "
                              "edge is not texture) or the literal premultiplied render (fine._photo_color)")
    photo_jacobian: str = _f("flow", choices=("flow", "render"),
                             doc="the photometric term's Jacobian in the LM step: 'render', the exact derivative of "
                                 "the rendered residuals (forward mode through the rasterizer, gegs.render.jvp; CPU); "
                                 "'flow', the direct-alignment optical-flow model (eq. 14-17) with a finite-difference "
                                 "image gradient, which comes out 0.62-0.91 of the true size at these view sizes "
                                 "(steps too long). Default 'flow': with 'render' the LM steps point closer to the "
                                 "finite-difference Gauss-Newton step, but from perturbed starts on 6 pairs the final "
                                 "errors were the same and the stage 1.7x slower (issue #23 note); CUDA uses 'flow'")
    sigma_photo: float = _f(0.05, range=(1e-3, 1.0), doc="color residual scale")
    max_geo_points: int = _f(30_000, range=(100, 10_000_000), doc="source points per level in the geometric term (random subset)")
    huber: float = _f(1.0, range=(0.01, 100.0), doc="Huber threshold of the point-to-plane residual, in voxels")
    gate: float = _f(3.0, range=(1.0, 20.0), doc="correspondence distance, in level voxels")
    first_gate: float = _f(0.5, range=(0.0, 5.0), doc="at least this correspondence distance (m) on the first level")
    mutual_levels: str = _f("last", choices=("all", "last", "none"), doc="levels that keep mutual nearest neighbours only")
    photo_levels: str = _f("all_but_last", choices=("all", "all_but_last", "first"),
                           doc="levels with the photometric term ('first': the superpoint level only)")
    tolerance: float = _f(0.01, range=(0.0, 1.0),
                          doc="a level ends when a step (rad + m) is below this fraction of its voxel: a 0.3 mm step "
                              "at the 8 cm level is noise the next level redoes (measured: half the LM iterations "
                              "were such steps, rejected, each one render and KD-tree pass)")
    photometric: str = _f("auto", choices=("auto", "on", "off"),
                          doc="use L_photo (eq. 10): 'auto' turns it on when the geometric term is degenerate "
                              "(flat walls, corridors: smallest/largest eigenvalue of its normalized Hessian below "
                              "degenerate_ratio); on the real pairs here it costs ~3x and does not beat geometry alone")
    degenerate_ratio: float = _f(1e-4, range=(0.0, 1.0), doc="'auto' threshold (measured: flat wall 4e-6, rooms >= 8e-4)")
    polish: str = _f("colored_icp", choices=("colored_icp", "none"),
                     doc="after the levels: one scale of Open3D colored ICP, kept only when the GT-free judge says "
                         "it tightens the fit (registration/polish.py: why, and the measurements); colorless "
                         "clouds skip it")
    polish_voxel: float = _f(0.01, range=(0.002, 0.2), doc="polish grid and correspondence radius (m)")
    polish_iterations: int = _f(15, range=(1, 200),
                                doc="polish colored-ICP iterations (15 since issue #22: where the polish is kept "
                                    "colored ICP has converged by then; where it drifts, the judge refuses it at "
                                    "15 as at 30. Chosen on 28 pairs, 7-Scenes frames 0-399 + synthetic: the "
                                    "same 9 kept and 19 refused, identical poses on 25, median polish 0.45 -> "
                                    "0.35 s; 10 flipped 2 verdicts)")
    polish_geo_tolerance: float = _f(0.05, range=(0.0, 1.0),
                                     doc="keep the polish when its point-to-plane residual is at most this fraction "
                                         "above the start's ...")
    polish_color_tolerance: float = _f(0.001, range=(0.0, 1.0), doc="... and its color residual at most this above")
    record_renders: bool = _f(False, doc="attach source/target renders of fixed views to every RefineStep event")
    record_size: int = _f(64, range=(16, 512), doc="side (px) of those renders")
    device: str = _f("cpu", doc="torch device for rendering (set from RegistrationConfig.device)")


@dataclass
class ModelConfig:
    """The learned GeGS-PCR network (``--matcher learned``, ``gegs.model``). A checkpoint carries its own
    copy of this block (what the weights were trained with); the shipped weights' block wins over these
    defaults when a checkpoint is loaded."""

    weights: str = _f("", doc="checkpoint path; '' = the checkpoint shipped inside the package")
    backbone: str = _f("lite", choices=("lite", "kpconv"),
                       doc="'lite': FPFH + color encoder + a learned patch aggregator (CPU-trainable, ships); "
                           "'kpconv': KPConv-FPN as in GeoTransformer's 3DMatch setup (paper-faithful)")
    point_voxel: float = _f(0.06, range=(0.02, 0.5), doc="point level of the lite backbone (m): FPFH and point matching")
    kpconv_voxel: float = _f(0.025, range=(0.01, 0.5), doc="first KPConv level voxel (m): levels v, 2v, 4v, then the superpoints; points decode to 2v (GeoTransformer 3DMatch: 2.5 cm)")
    patch_size: int = _f(32, range=(4, 256), doc="points per superpoint patch in point matching")
    dim: int = _f(64, range=(16, 512), doc="superpoint feature width d_t (64 since issue #20: 4x cheaper than 128 "
                                            "on CPU, and the descriptor prior carries what the handcrafted "
                                            "features know)")
    point_dim: int = _f(32, range=(8, 256), doc="point feature width")
    color_dim: int = _f(16, range=(4, 128), doc="color encoder output width (eq. 2)")
    heads: int = _f(4, range=(1, 16), doc="attention heads")
    blocks: tuple = _f(("self", "cross", "self", "cross"), max_len=12,
                       doc="attention layer order (eq. 20-21 + cross); GeoTransformer uses 3 x (self, cross), the "
                           "CPU-trained default 2 x (measured: 0.6 s vs 2.0 s per training iteration with embed_dim 16 vs 32)")
    embed_dim: int = _f(16, range=(8, 128), doc="width of each pairwise 3DGS embedding before the per-head bias")
    sigma_d: float = _f(0.2, range=(0.01, 5.0), doc="eq. 22 distance sensitivity (m)")
    sigma_gs: float = _f(0.05, range=(0.01, 0.1), doc="eq. 19 Gaussian embedding sensitivity")
    sigma_a: float = _f(15.0, range=(1.0, 90.0), doc="eq. 24 angle sensitivity (deg)")
    angle_k: int = _f(3, range=(1, 16), doc="eq. 24 neighbours k")
    lambda_g: float = _f(0.5, range=(0.01, 1.0), doc="eq. 21 weight of the geometric bias")
    geo_bias: str = _f("query", choices=("query", "log1p_relu", "linear"),
                       doc="eq. 21's E_geo term: 'query' (default): GeoTransformer's query-dependent "
                           "lambda_g * q_i . (E_ij W) / sqrt(d_h), so each query weighs the geometry its own way; "
                           "'log1p_relu': lambda_g*log(1+relu(E W)) per head, one scalar per pair and head (the "
                           "printed log(1+E) is undefined for E <= -1); 'linear': lambda_g*E W")
    embedding_table: int = _f(8192, range=(0, 65536),
                              doc="eq. 19/22-24 PE(x) W looked up in a table of this many samples of x (linearly "
                                  "interpolated; the N x N sin/cos were ~80% of the network's time: "
                                  "embedding.tabulated); 0 = exact sinusoids. Also an inference knob: a "
                                  "checkpoint trained either way runs either way (the grids are not weights)")
    hue_encoding: str = _f("circular", choices=("circular", "scalar"),
                           doc="HSV color vector: (s cos 2 pi h, s sin 2 pi h, s, v) (hue is an angle) or the "
                               "scalar (h, s, v) that wraps at red (weights before issue #20)")
    point_geometry: str = _f("ppf", choices=("ppf", "radial"),
                             doc="local geometry of a point in its patch: point-pair features against the "
                                 "superpoint's eq. 4 Gaussian (distance, the three normal/offset angles, sign-"
                                 "invariant) or the distance alone (before issue #20)")
    point_inputs: str = _f("fpfh_hist", choices=("fpfh_hist", "fpfh"),
                           doc="point descriptor entering the backbone: FPFH + neighbourhood HSV histograms "
                               "(the training-free matcher's) or FPFH alone")
    patch_attention: int = _f(1, range=(0, 4),
                              doc="point-level attention layers before Sinkhorn: each one attends inside the "
                                  "patch, then across the matched patch pair")
    descriptor_prior: bool = _f(True, doc="add a learned multiple of the training-free descriptors' cosine to the "
                                          "Sinkhorn scores and append the patch-mean descriptor (learned weight) "
                                          "to the superpoint features: the network starts from what FPFH + color "
                                          "already knows and learns the rest")
    gs_embedding: str = _f("product", choices=("product", "sum"),
                           doc="eq. 19 reading: PE(dSigma*dmu/sigma_gs) (printed '(dS + dS) dmu', the doubled term "
                               "read as one) or PE((dSigma + dmu)/sigma_gs)")
    gs_topk: int = _f(3, range=(2, 5), doc="eq. 5 top-k fusion of neighbouring Gaussians")
    gs_encoder: str = _f("invariant", choices=("invariant", "raw"),
                         doc="eq. 5 reading: mu and vec(Sigma) enter as rotation-invariant quantities (log eigenvalues, "
                             "neighbour distances) so matching is SE(3)-invariant; 'raw' concatenates them as printed")
    last_color: str = _f("raw", choices=("raw", "encoded"),
                         doc="eq. 3 at l = L: concatenate the raw color vector (the text: 'without the color encoder') "
                             "or the encoder's output")
    color_space: str = _f("hsv", choices=("hsv", "lab", "rgb"), doc="Sec. 3.1: HSV indoors, LAB outdoors")
    lora_rank: int = _f(0, range=(0, 64), doc="LoRA rank on the embedding and attention projections (0 = off)")
    lora_alpha: float = _f(8.0, range=(0.1, 128.0), doc="LoRA scale numerator (scale = alpha / rank)")
    sinkhorn_iterations: int = _f(20, range=(1, 200), doc="log-domain Sinkhorn iterations in point matching")
    superpoint_top_k: int = _f(3, range=(1, 32), doc="candidate target superpoints per source superpoint")
    max_superpoint_matches: int = _f(256, range=(8, 4096), doc="superpoint correspondences kept, best first")
    point_threshold: float = _f(0.05, range=(0.0, 1.0), doc="minimum Sinkhorn assignment probability of a point match")
    point_matching: str = _f("descriptor", choices=("descriptor", "sinkhorn", "both"),
                             doc="inference: points inside the network's matched patches as mutual nearest "
                                 "neighbours of the training-free FPFH + color descriptor (default: chosen on the "
                                 "selection split, README), by the network's Sinkhorn (the paper, GeoTransformer) "
                                 "or the union of both ('both': on the selection split the same RR with a lower "
                                 "IR, so not the default; on the 54 kitchen pairs at 10-30% RR 63.0% against "
                                 "53.7% / 59.3%: the two fail on different pairs, README)")
    global_matches: bool = _f(False, doc="inference: also keep global mutual-NN descriptor matches (group -1), "
                                         "as the training-free matcher's fpfh.global_matches")
    attention_top_k: int = _f(8, range=(1, 64), doc="attention weights per query kept for the debugger")
    # Table 3 ablations (all on = the full model)
    use_color: bool = _f(True, doc="False = 'w/o color': colors replaced by grey everywhere")
    use_color_encoder: bool = _f(True, doc="False = 'w/o color encoder': raw color concatenated at every level")
    use_3dgs: bool = _f(True, doc="False = 'w/o 3DGS': no Gaussian encoder (eq. 5) and no Gaussian embedding (eq. 19)")
    use_geo_3dgs: bool = _f(True, doc="False = 'w/o Geometric-3DGS': no pairwise 3DGS embedding bias in self-attention")


@dataclass
class TrainConfig:
    """``gegs train``: data, schedule and bookkeeping (the paper's setup: Adam, lr 1e-4, per-epoch decay,
    batch size 1; GeoTransformer's losses). ``model`` is the network being trained."""

    out: str = _f("runs/train", doc="run folder: checkpoints, metrics.csv, train.rrd")
    seven_scenes: str = _f("", doc="7-Scenes-style RGB-D frame folder ('' = $GEGS_SHARED_DATA/7scenes_redkitchen/seq_0_499)")
    train_first: int = _f(0, range=(0, 1_000_000), doc="first frame used for training pairs")
    train_last: int = _f(399, range=(0, 1_000_000), doc="last frame used for training pairs (inclusive)")
    val_first: int = _f(400, range=(0, 1_000_000), doc="first frame of the validation pairs (never trained on)")
    val_last: int = _f(449, range=(0, 1_000_000),
                       doc="last frame of the validation pairs (inclusive); 450-499 are the report split, which "
                           "chooses nothing")
    val_synthetic: int = _f(40, range=(0, 1000), doc="synthetic checkpoint-selection pairs (seeds 5000-...) in validation")
    real_variants: int = _f(3, range=(1, 16), doc="scans per real frame: as captured + re-captures (fresh depth "
                                                  "noise, random pose and grid offset, features recomputed)")
    synthetic_sensor: bool = _f(True, doc="per-seed camera, Kinect-like sensor and room, ambiguous pairs dropped "
                                          "(gegs.data.synthetic.training); False = the fixed evaluation generator")
    val_stride: int = _f(5, range=(1, 100), doc="every n-th validation frame")
    val_pairs: int = _f(40, range=(1, 10_000), doc="validation pairs used during training (evenly spaced)")
    data: str = _f("", doc="a 3DMatch/Color3DMatch folder (cloud_bin_*.npy|ply + gt.log per scene) to train on instead")
    synthetic_pairs: int = _f(300, range=(0, 5000), doc="synthetic training seeds (0..n-1, below 5000); ambiguous ones are dropped")
    synthetic_share: float = _f(0.3, range=(0.0, 1.0), doc="fraction of iterations drawn from synthetic pairs")
    real_share_only: bool = _f(False, doc="train on real frames only (the LoRA adaptation stage)")
    min_overlap: float = _f(0.1, range=(0.0, 1.0), doc="training pairs' overlap range (3DMatch convention, smaller side)")
    max_overlap: float = _f(0.9, range=(0.0, 1.0), doc="...")
    iterations: int = _f(20_000, range=(1, 10_000_000), doc="total optimizer steps")
    batch_size: int = _f(1, range=(1, 1024), doc="pairs per optimizer step (the effective batch: under torchrun, "
                                                  "split over the processes; the paper trains with 1)")
    max_minutes: float = _f(0.0, range=(0.0, 100_000.0), doc="stop (after a checkpoint) after this many minutes; 0 = no limit")
    epoch_length: int = _f(1000, range=(1, 1_000_000), doc="iterations per 'epoch' (the lr decays once per epoch)")
    lr: float = _f(1e-4, range=(1e-7, 1.0), doc="Adam learning rate")
    lr_decay: float = _f(0.95, range=(0.1, 1.0), doc="lr factor per epoch")
    weight_decay: float = _f(1e-6, range=(0.0, 1.0), doc="Adam weight decay")
    grad_clip: float = _f(5.0, range=(0.0, 1000.0), doc="gradient norm clip (0 = off)")
    point_loss_weight: float = _f(1.0, range=(0.0, 100.0), doc="weight of the point-matching loss")
    point_pairs: int = _f(64, range=(1, 1024), doc="ground-truth superpoint pairs per iteration for the point loss")
    max_superpoints: int = _f(384, range=(16, 100_000), doc="spatial crop of larger scans to this many superpoints per side")
    rotation_deg: float = _f(180.0, range=(0.0, 180.0), doc="random rotation of the source, up to this angle")
    depth_noise: float = _f(0.002, range=(0.0, 0.05), doc="extra depth noise (m) along the viewing ray, scaled by depth^2")
    exposure: float = _f(0.2, range=(0.0, 1.0), doc="per-channel gain in [1-x, 1+x] and offset in [-x/4, x/4]")
    checkpoint_minutes: float = _f(5.0, range=(0.1, 1000.0), doc="save a resumable checkpoint this often")
    val_minutes: float = _f(15.0, range=(0.5, 10_000.0), doc="validate this often (and at the end)")
    init: str = _f("", doc="start from this checkpoint's weights (fine-tuning / LoRA); '' = random init")
    lora_rank: int = _f(0, range=(0, 64), doc="> 0: freeze the network and train rank-r LoRA adapters only")
    seed: int = _f(0, doc="RNG seed (data order, augmentation, init)")
    threads: int = _f(0, range=(0, 256), doc="torch threads (0 = torch's default)")
    device: str = _f("cpu", doc="torch device")
    cache: str = _f("", doc="feature cache folder ('' = ~/.cache/gegs/train)")
    model: ModelConfig = field(default_factory=ModelConfig)
    registration: dict = field(default_factory=dict)  # RegistrationConfig overrides used for validation

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> TrainConfig:
        d = dict(d or {})
        reg = d.pop("registration", {})
        cfg = _from_dict(cls, d, "")
        if not isinstance(reg, dict):
            raise ConfigError(f"config registration: expected an object, got {type(reg).__name__}")
        cfg.registration = reg
        return cfg.validate()

    def validate(self) -> TrainConfig:
        _validate(self, "")
        RegistrationConfig.from_dict(self.registration)
        if self.train_first > self.train_last or self.val_first > self.val_last:
            raise ConfigError("config train_first..train_last / val_first..val_last: empty frame range")
        if not (self.train_last < self.val_first or self.val_last < self.train_first):
            raise ConfigError(f"config: training frames {self.train_first}-{self.train_last} overlap the validation "
                              f"frames {self.val_first}-{self.val_last}; validation must never be trained on")
        if self.min_overlap >= self.max_overlap:
            raise ConfigError(f"config min_overlap {self.min_overlap} must be below max_overlap {self.max_overlap}")
        return self


@dataclass
class RegistrationConfig:
    """The whole pipeline's configuration (coarse stage; the fine stage adds its own block)."""

    device: str = _f("cpu", doc="torch device for the learned parts and rendering")
    matcher: str = _f("learned", choices=("fpfh", "learned"),
                      doc="superpoint matcher: 'learned' (the GeGS-PCR network, shipped weights; on held-out 7-Scenes "
                          "pairs at 10-30% overlap it registers 59% against 2%) or 'fpfh' (training-free FPFH + "
                          "color: no torch, 4x faster matching)")
    matcher_fallback: bool = _f(True, doc="learned matcher: when its pose fails the success gate, match again with "
                                          "the training-free one and keep that if it passes (details.matcher says "
                                          "which); the network has seen one real scene, FPFH generalizes differently")
    coarse: str = _f("lgr", choices=("lgr", "ransac", "none"),
                     doc="robust estimator: 'lgr' (GeoTransformer-style local-to-global) or 'ransac'; 'none' skips "
                         "the coarse stage (use with init)")
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    superpoints: SuperpointConfig = field(default_factory=SuperpointConfig)
    fpfh: FPFHMatcherConfig = field(default_factory=FPFHMatcherConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    gaussian_registration: GaussianRegistrationConfig = field(default_factory=GaussianRegistrationConfig)
    fine: FineConfig = field(default_factory=FineConfig)

    # ------------------------------------------------------------------ (de)serialization
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> RegistrationConfig:
        cfg = _from_dict(cls, d or {}, "")
        cfg.validate()
        return cfg

    def validate(self) -> RegistrationConfig:
        _validate(self, "")
        if len(self.fine.levels) != len(self.fine.iterations):
            raise ConfigError(f"config fine.iterations: one count per level expected ({len(self.fine.levels)}), "
                              f"got {len(self.fine.iterations)}")
        return self


def merge_overrides(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``, nested blocks merged key by key (what ``over`` sets wins); neither is
    changed. Config dicts are layered this way: the app's defaults under a job's, a benchmark method's
    switch over the user's overrides."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge_overrides(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def resolve(base: RegistrationConfig | dict | None = None, *overrides: dict | None) -> RegistrationConfig:
    """The one way a run's config is made (CLI, Python API, app, bench): ``base`` (a config, its dict form
    as in ``--config``, or None for the defaults), then each override dict on top, nested blocks merged
    key by key. A ``None`` value in an override means "not given" and leaves the value below it, so a
    CLI flag the user did not type (argparse default None) cannot override ``--config``. Returns a new
    validated config; ``base`` is never changed. Raises ``ConfigError`` naming a bad key or value."""
    if isinstance(base, RegistrationConfig):
        d = base.to_dict()
    elif base is None or isinstance(base, dict):
        d = dict(base or {})
    else:
        raise ConfigError(f"config: expected a gegs.RegistrationConfig, a dict or None, got {type(base).__name__}")
    for over in overrides:
        if over:
            d = merge_overrides(d, _given(over))
    return RegistrationConfig.from_dict(d)


def _given(d: dict) -> dict:
    """``d`` without its None values (at any depth) and without blocks left empty by that."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            v = _given(v)
            if v:
                out[k] = v
        elif v is not None:
            out[k] = v
    return out


def _from_dict(cls, d: dict, prefix: str):
    if not isinstance(d, dict):
        raise ConfigError(f"config{prefix}: expected an object, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in d.items():
        if k not in fields:
            raise ConfigError(f"config{prefix}: unknown key {_short(k)} (expected one of {sorted(fields)})")
        f = fields[k]
        sub = f.default_factory if f.default_factory is not dataclasses.MISSING else None  # type: ignore[misc]
        if sub is not None and dataclasses.is_dataclass(sub):
            kwargs[k] = _from_dict(sub, v, f"{prefix}.{k}")
        elif isinstance(f.default, tuple):
            if not isinstance(v, (list, tuple)):
                raise ConfigError(f"config{prefix}.{k}: expected a list, got {_short(v)}")
            kwargs[k] = tuple(v)
        else:
            kwargs[k] = v
    return cls(**kwargs)


def _short(v: Any, limit: int = 80) -> str:
    """``repr(v)`` clipped (:func:`gegs.errors.clip_token`): error messages echo client values, never whole.
    (Its count has no thousands separator, as tests/test_config.py pins: "100002 characters".)"""
    return clip_token(repr(v), limit, grouped=False)


def _validate(obj, prefix: str) -> None:
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        name = f"{prefix}.{f.name}".lstrip(".")
        if dataclasses.is_dataclass(v):
            _validate(v, name)
            continue
        default = f.default
        max_len = f.metadata.get("max_len")
        if isinstance(default, tuple) and isinstance(v, tuple) and max_len is not None and len(v) > max_len:
            raise ConfigError(f"config {name}: at most {max_len} entries allowed, got {len(v)}")
        if isinstance(default, tuple) and default and isinstance(default[0], str):
            allowed = set(default)
            if not isinstance(v, tuple) or not v or not all(isinstance(x, str) and x in allowed for x in v):
                raise ConfigError(f"config {name}: expected a non-empty list of {sorted(allowed)}, got {_short(v)}")
            continue
        if isinstance(default, tuple):
            if not isinstance(v, tuple) or not v or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in v):
                raise ConfigError(f"config {name}: expected a non-empty list of positive numbers, got {_short(v)}")
            if default and isinstance(default[0], int) and not all(float(x).is_integer() for x in v):
                raise ConfigError(f"config {name}: expected a list of integers, got {_short(v)}")
            r = f.metadata.get("range")
            bad = [x for x in v if r is not None and not (r[0] <= x <= r[1])]
            if bad:
                raise ConfigError(f"config {name}: {bad[0]!r} is outside the allowed range [{r[0]}, {r[1]}]")
            continue
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise ConfigError(f"config {name}: expected true/false, got {_short(v)}")
        elif isinstance(default, (int, float)) and not isinstance(default, bool):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"config {name}: expected a number, got {_short(v)}")
            if isinstance(default, int) and not isinstance(default, bool) and not float(v).is_integer():
                raise ConfigError(f"config {name}: expected an integer, got {_short(v)}")
        elif isinstance(default, str) and not isinstance(v, str):
            raise ConfigError(f"config {name}: expected a string, got {_short(v)}")
        r = f.metadata.get("range")
        if r is not None and not (r[0] <= v <= r[1]):
            raise ConfigError(f"config {name}: {_short(v)} is outside the allowed range [{r[0]}, {r[1]}]")
        c = f.metadata.get("choices")
        if c is not None and v not in c:
            raise ConfigError(f"config {name}: {_short(v)} is not one of {list(c)}")
