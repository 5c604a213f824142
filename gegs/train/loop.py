"""``gegs train``: the training loop (the paper's setup: Adam, lr 1e-4 decayed per epoch, batch 1).

Every iteration draws one pair as a pure function of ``(seed, iteration)``, so ``--resume`` continues
exactly where a run stopped: the checkpoint holds the weights, the optimizer and schedule, the
iteration (= the data position) and the best validation so far. Losses go to ``metrics.csv``,
validation to ``val.csv``, both also to a rerun recording (``train-<session>.rrd``); ``best.pt`` is
the checkpoint with the best validation registration recall (ties: inlier ratio), which is how runs
are early-stopped against fitting one scene.

Data parallel: under ``torchrun --nproc_per_node W -m gegs.cli train ...`` (gloo on CPU, nccl on CUDA)
each optimizer step's ``batch_size`` pairs are split over the W processes (pair b goes to rank b mod W),
each process backpropagates ``loss_b / batch_size`` for its pairs, and the gradients are summed over the
processes (:class:`Distributed`), so every process takes the step one process with the same
``batch_size`` and seed takes (tested with two CPU processes). The gradients are summed by hand rather
than through ``DistributedDataParallel`` because a parameter that no pair of the step reached (the point
matcher on a pair without labels) must stay without a gradient, as in one process, so that Adam skips
it; DDP would give it a zero gradient and Adam would still move it. Rank 0 alone validates, logs and
writes checkpoints, and decides for all when to.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gegs.config import RegistrationConfig, TrainConfig
from gegs.model import checkpoint
from gegs.model.gegs_pcr import GeGSPCR, build_model
from gegs.model.lora import enable_lora
from gegs.model.losses import circle_loss, point_labels, point_loss
from gegs.train.samples import TrainSample, make_sample
from gegs.train.sources import ScanSet

# What a run started before a TrainConfig field existed used (see gegs.model.checkpoint.LEGACY).
TRAIN_LEGACY = {"real_variants": 1, "synthetic_sensor": False, "val_synthetic": 0}


@dataclass
class LossRecord:
    total: float
    circle: float
    point: float
    n_pos: int
    n_point_labels: int


@dataclass
class ValResult:
    """Validation on pairs the run never trains on. rr: RRE < 15 deg and RTE < 30 cm after LGR; ir:
    mean inlier ratio of the point matches (10 cm); fmr: fraction of pairs with IR > 5%; per bin."""

    n: int
    rr: float
    ir: float
    fmr: float
    rr_lo: float
    rr_hi: float
    n_lo: int
    n_hi: int
    seconds: float

    def better_than(self, other: ValResult | None) -> bool:
        return other is None or (self.rr, self.ir) > (other.rr, other.ir)


def compute_loss(net: GeGSPCR, s: TrainSample, point_pairs: int, point_weight: float, point_radius: float
                 ) -> tuple[torch.Tensor, LossRecord]:
    out = net(s.src, s.tgt)
    lc = circle_loss(out.sp_src, out.sp_tgt, s.overlaps)
    o = s.overlaps
    both = s.src.mask.any(1)[:, None] & s.tgt.mask.any(1)[None, :]  # patches with points at the point level
    idx = ((o > 0.1) & both).nonzero()
    n_pos = int((o > 0.1).sum())
    lp = torch.zeros((), device=out.sp_src.device)
    n_lab = 0
    if len(idx):
        idx = idx[o[idx[:, 0], idx[:, 1]].argsort(descending=True)[:point_pairs]]
        ps, pt = s.src.patches[idx[:, 0]], s.tgt.patches[idx[:, 1]]
        la = net.match_patches(out, ps, pt)
        lab = point_labels(s.src.points, s.tgt.points, ps, pt, s.T, point_radius)
        n_lab = int(lab[:, :-1, :-1].sum())
        lp = point_loss(la, lab)
    loss = lc + point_weight * lp
    return loss, LossRecord(float(loss.detach()), float(lc.detach()), float(lp.detach()), n_pos, n_lab)


class PairSampler:
    """Draws (scan set, pair) with overlap spread evenly over [min, max] in 0.1-wide bins, a share of
    synthetic pairs, as a pure function of (seed, iteration)."""

    def __init__(self, real: list[ScanSet], synth: ScanSet | None, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.synth = synth if (synth is not None and len(synth.pairs) and not cfg.real_share_only) else None
        self.bins: list[tuple[ScanSet, np.ndarray]] = []
        edges = np.arange(cfg.min_overlap, cfg.max_overlap + 1e-9, 0.1)
        for lo, hi in zip(edges[:-1], edges[1:]):
            for ss in real:
                k = np.nonzero((ss.overlap >= lo) & (ss.overlap < hi))[0]
                if len(k):
                    self.bins.append((ss, k))
        if not self.bins and self.synth is None:
            raise ValueError(f"no training pairs with overlap in [{cfg.min_overlap}, {cfg.max_overlap}]")

    def draw(self, iteration: int) -> tuple[np.random.Generator, ScanSet, int]:
        rng = np.random.default_rng([self.cfg.seed, iteration])
        if self.synth is not None and (not self.bins or rng.random() < self.cfg.synthetic_share):
            ok = np.nonzero(self.synth.overlap >= self.cfg.min_overlap - 0.05)[0]
            return rng, self.synth, int(rng.choice(ok if len(ok) else np.arange(len(self.synth.pairs))))
        ss, k = self.bins[int(rng.integers(len(self.bins)))]
        return rng, ss, int(rng.choice(k))


def sample(ss: ScanSet, k: int, rng: np.random.Generator, cfg: TrainConfig, reg: RegistrationConfig,
           augment: bool = True) -> TrainSample:
    src, tgt, T, name = ss.view_pair(k, rng if augment else None)
    return make_sample(src, tgt, T, rng, sp_voxel=reg.superpoints.voxel, mcfg=cfg.model,
                       rotation_deg=cfg.rotation_deg if augment else 0.0,
                       depth_noise=cfg.depth_noise if augment else 0.0, exposure=cfg.exposure if augment else 0.0,
                       overlap=float(ss.overlap[k]), name=name,
                       max_superpoints=cfg.max_superpoints if augment else 0)


@torch.no_grad()
def validate(net: GeGSPCR, val: ScanSet, keep: np.ndarray, cfg: TrainConfig, reg: RegistrationConfig) -> ValResult:
    """Network -> matches -> LGR (the pipeline's estimator and settings) on each validation pair."""
    from gegs import metrics
    from gegs.registration.estimators import lgr

    t0 = time.perf_counter()
    net.eval()
    e = reg.estimator
    m = cfg.model
    ok, irs, bins = [], [], []
    for k in keep:
        s = sample(val, int(k), np.random.default_rng(int(k)), cfg, reg, augment=False)
        out = net(s.src, s.tgt)
        mo = net.match(out, s.src, s.tgt, top_k=m.superpoint_top_k, max_matches=m.max_superpoint_matches,
                       threshold=m.point_threshold)
        P = s.src.points[mo.src_idx].numpy()
        Q = s.tgt.points[mo.tgt_idx].numpy()
        T = s.T.numpy().astype(np.float64)
        ir = metrics.inlier_ratio(P, Q, T)
        success = False
        if len(P) >= 3:
            est = lgr(P, Q, mo.scores.numpy(), mo.group.numpy(), tau=e.inlier_threshold, rounds=e.refine_iterations,
                      seeds=e.compatibility_seeds, verify=None, agreement_weight=e.agreement_weight)
            success = bool(metrics.rre(est.T, T) < 15.0 and metrics.rte(est.T, T) < 0.3)
        ok.append(success)
        irs.append(ir)
        bins.append(s.overlap >= 0.3)
    net.train()
    ok_a, ir_a, hi = np.array(ok), np.array(irs), np.array(bins)
    f = lambda x: float(x.mean()) if len(x) else float("nan")  # noqa: E731
    return ValResult(len(ok_a), f(ok_a), f(ir_a), f(ir_a > 0.05), f(ok_a[~hi]), f(ok_a[hi]), int((~hi).sum()),
                     int(hi.sum()), time.perf_counter() - t0)


def val_subset(val: ScanSet, n: int, min_overlap: float = 0.1) -> np.ndarray:
    """``n`` validation pairs, half of them at 10-30% overlap where there are enough (evenly spaced in
    each bin): consecutive frames overlap mostly > 30%, and a subset drawn evenly over all pairs
    chose checkpoints on easy pairs alone (1 of 48 below 30%)."""
    lo = np.nonzero((val.overlap >= min_overlap) & (val.overlap < 0.3))[0]
    hi = np.nonzero(val.overlap >= 0.3)[0]
    if len(lo) + len(hi) <= n:
        return np.concatenate([lo, hi])

    def even(k: np.ndarray, m: int) -> np.ndarray:
        return k if len(k) <= m else k[np.linspace(0, len(k) - 1, m).round().astype(int)]

    a = even(lo, n // 2)
    return np.sort(np.concatenate([a, even(hi, n - len(a))]))


def load_sources(cfg: TrainConfig, reg: RegistrationConfig) -> tuple[list[ScanSet], ScanSet | None, ScanSet]:
    from gegs.train import sources

    shared = Path(os.environ.get("GEGS_SHARED_DATA", Path(__file__).resolve().parents[2].parent / "shared" / "data"))
    seq = Path(cfg.seven_scenes) if cfg.seven_scenes else shared / "7scenes_redkitchen" / "seq_0_499"
    if cfg.data:
        real = [sources.threedmatch(cfg.data, reg, cache=cfg.cache)]
    else:
        real = [sources.rgbd_frames(seq, cfg.train_first, cfg.train_last, reg, max_gap=150, pair_stride=4,
                                    cache=cfg.cache, variants=cfg.real_variants)]
    synth = sources.synthetic(cfg.synthetic_pairs, reg, min_overlap=cfg.min_overlap, max_overlap=cfg.max_overlap,
                              cache=cfg.cache, sensor=cfg.synthetic_sensor) \
        if cfg.synthetic_pairs and not cfg.real_share_only else None
    val = sources.rgbd_frames(seq, cfg.val_first, cfg.val_last, reg, stride=cfg.val_stride, max_gap=10**6,
                              cache=cfg.cache)
    if cfg.val_synthetic:  # the checkpoint-selection seeds (5000-5999): rooms training never saw
        vs = sources.synthetic(cfg.val_synthetic, reg, min_overlap=0.1, max_overlap=0.45, cache=cfg.cache,
                               split="select")
        val = sources.concat("validation", [_one_variant(val), vs])
    return real, synth, val


def _one_variant(ss: ScanSet) -> ScanSet:
    if ss.variants == 1:
        return ss
    V = ss.variants
    return ScanSet(ss.name, ss.scans[::V], ss.pairs, ss.T, ss.overlap)


class Logger:
    """metrics.csv + val.csv + a rerun recording of both."""

    def __init__(self, out: Path, session: int) -> None:
        self.out = out
        self.rec = None
        try:
            import rerun as rr

            self.rr = rr
            self.rec = rr.RecordingStream("gegs-train", recording_id=f"{out.name}-{session}")
            self.rec.save(str(out / f"train-{session}.rrd"))
        except Exception:  # noqa: BLE001 - a recording is a convenience, never a reason to stop training
            self.rec = None

    def _row(self, name: str, row: dict[str, Any]) -> None:
        path = self.out / name
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            if new:
                w.writeheader()
            w.writerow(row)

    def loss(self, it: int, lr: float, rec: LossRecord, elapsed: float) -> None:
        self._row("metrics.csv", {"iteration": it, "elapsed_s": round(elapsed, 1), "lr": lr, "loss": rec.total,
                                  "circle": rec.circle, "point": rec.point, "n_pos": rec.n_pos})
        if self.rec is not None:
            self.rec.set_time("iteration", sequence=it)
            for k in ("total", "circle", "point"):
                self.rec.log(f"loss/{k}", self.rr.Scalars(getattr(rec, k)))

    def val(self, it: int, v: ValResult) -> None:
        self._row("val.csv", {"iteration": it, **dataclasses.asdict(v)})
        if self.rec is not None:
            self.rec.set_time("iteration", sequence=it)
            for k in ("rr", "ir", "fmr", "rr_lo", "rr_hi"):
                x = getattr(v, k)
                if not math.isnan(x):
                    self.rec.log(f"val/{k}", self.rr.Scalars(x))

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()


class Distributed:
    """The torchrun process group, or a world of one. ``from_env`` joins it when ``WORLD_SIZE`` > 1."""

    def __init__(self, rank: int = 0, world: int = 1, dist=None, device: str = "cpu") -> None:
        self.rank, self.world, self.dist, self.device = rank, world, dist, torch.device(device)

    @classmethod
    def from_env(cls, device: str) -> Distributed:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        import torch.distributed as dist

        cuda = str(device).startswith("cuda")
        if cuda:  # one GPU per process: torchrun's LOCAL_RANK picks it
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
            torch.cuda.set_device(torch.device(device))
        if not dist.is_initialized():
            dist.init_process_group("nccl" if cuda else "gloo")
        return cls(dist.get_rank(), dist.get_world_size(), dist, device)

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.dist is not None:
            self.dist.barrier()

    def sum_(self, t: torch.Tensor) -> torch.Tensor:
        if self.dist is not None:
            self.dist.all_reduce(t)
        return t

    def decide(self, flags: list[bool]) -> list[bool]:
        """Rank 0's decisions (validate, checkpoint, stop), taken by every rank."""
        if self.dist is None:
            return flags
        t = torch.tensor([float(f) for f in flags], device=self.device)
        self.dist.broadcast(t, 0)
        return [bool(x) for x in t.tolist()]

    def sum_grads(self, params: list[torch.nn.Parameter]) -> None:
        """Sum each parameter's gradient over the ranks; one that no rank produced stays None."""
        if self.dist is None:
            return
        have = torch.tensor([float(p.grad is not None) for p in params], device=self.device)
        self.dist.all_reduce(have)
        flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params])
        self.dist.all_reduce(flat)
        off = 0
        for p, h in zip(params, have.tolist()):
            n = p.numel()
            p.grad = flat[off:off + n].view_as(p).clone() if h > 0 else None
            off += n

    def close(self) -> None:
        if self.dist is not None and self.dist.is_initialized():
            self.dist.destroy_process_group()


def train(cfg: TrainConfig, *, resume: bool = False, progress: bool = True, log=print,
          resume_overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run (or resume) training. Returns a summary (iterations, best validation, paths).

    On ``resume`` the run's own config (stored in ``out/last.pt``) wins; ``resume_overrides`` may
    extend it (``iterations``, ``max_minutes``, ``val_minutes``, ``checkpoint_minutes``)."""
    from tqdm import tqdm

    reg = RegistrationConfig.from_dict(cfg.registration)
    reg.model = cfg.model
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    ddp = Distributed.from_env(cfg.device)
    if ddp.world > 1:
        if cfg.batch_size % ddp.world:
            raise ValueError(f"batch_size {cfg.batch_size} does not split over {ddp.world} processes "
                             f"(make it a multiple of --nproc_per_node)")
        cfg = dataclasses.replace(cfg, device=str(ddp.device))
        progress = progress and ddp.main
        if not ddp.main:
            log = lambda *a, **k: None  # noqa: E731 - rank 0 speaks for the run
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    last_path, best_path = out / "last.pt", out / "best.pt"

    state: dict[str, Any] | None = None
    if resume:
        if not last_path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {last_path}")
        state = torch.load(last_path, map_location="cpu", weights_only=False)
        stored = state["train_config"]
        for k, v in (resume_overrides or {}).items():
            if k not in ("iterations", "max_minutes", "val_minutes", "checkpoint_minutes"):
                raise ValueError(f"--resume: {k} cannot change in a resumed run")
            stored[k] = v
        # the run's own config wins on resume; fields it predates take the values it ran with
        from gegs.model.checkpoint import LEGACY

        stored = {**{k: v for k, v in TRAIN_LEGACY.items() if k not in stored}, **stored}
        stored["model"] = {**{k: v for k, v in LEGACY.items() if k not in stored.get("model", {})},
                           **stored.get("model", {})}
        cfg = TrainConfig.from_dict(stored)
        reg.model = cfg.model

    net = build_model(cfg.model)
    n_trainable = sum(p.numel() for p in net.parameters())
    if cfg.init and state is None:
        ck = checkpoint.load(cfg.init)
        # the architecture comes from the checkpoint; the embedding's evaluation (table or exact sinusoids:
        # no weights) is the config's, and the input ablation 'w/o color' may be switched on
        init_cfg = dataclasses.replace(checkpoint.model_config_from(ck["model_config"]),
                                       embedding_table=cfg.model.embedding_table)
        net = build_model(dataclasses.replace(init_cfg, lora_rank=0))
        net.load_state_dict(ck["model"])
        cfg.model = dataclasses.replace(init_cfg, lora_rank=cfg.lora_rank, use_color=cfg.model.use_color)
        n_trainable = sum(p.numel() for p in net.parameters())  # the checkpoint's network, not cfg.model's
        reg.model = cfg.model
    if cfg.lora_rank > 0:
        n_trainable = enable_lora(net, cfg.lora_rank, cfg.model.lora_alpha)
        cfg.model = dataclasses.replace(cfg.model, lora_rank=cfg.lora_rank)
    net = net.to(cfg.device).train()
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=cfg.lr_decay)
    it, elapsed, best, session = 0, 0.0, None, 0
    if state is not None:
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        it, elapsed, session = state["iteration"], state["elapsed"], state["session"] + 1
        best = ValResult(**state["best"]) if state.get("best") else None
        torch.set_rng_state(state["torch_rng"])

    if not ddp.main:
        ddp.barrier()  # rank 0 builds the feature caches first; the others then read them
    real, synth, val = load_sources(cfg, reg)
    if ddp.main:
        ddp.barrier()
    sampler = PairSampler(real, synth, cfg)
    keep = val_subset(val, cfg.val_pairs)
    logger = Logger(out, session) if ddp.main else None
    log(f"gegs train: {n_trainable} trainable parameters, {sum(len(r.pairs) for r in real)} real pairs, "
        f"{0 if synth is None else len(synth.pairs)} synthetic, {len(keep)} validation pairs; from iteration {it}")

    def payload() -> dict[str, Any]:
        return {"model": net.state_dict(), "model_config": dataclasses.asdict(cfg.model),
                "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "iteration": it,
                "elapsed": elapsed, "session": session, "best": None if best is None else dataclasses.asdict(best),
                "train_config": cfg.to_dict(), "torch_rng": torch.get_rng_state()}

    def ship(v: ValResult) -> None:
        checkpoint.save(best_path, {"model": net.state_dict(), "model_config": dataclasses.asdict(cfg.model),
                                    "meta": {"iteration": it, "elapsed_s": elapsed, "val": dataclasses.asdict(v),
                                             "train_config": cfg.to_dict()}})

    t_session = time.perf_counter()
    t_ck = t_val = time.perf_counter()
    bar = tqdm(total=cfg.iterations, initial=it, disable=not progress, dynamic_ncols=True)
    radius = cfg.model.point_voxel
    B = cfg.batch_size
    try:
        while it < cfg.iterations:
            t_it = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            # this rank's share of the step's pairs (all of them in one process); pair b of step `it` is
            # the sampler's draw it * B + b, so B = 1 is the historical one-pair-per-step sequence
            sums = torch.zeros(6, dtype=torch.float64)  # total, circle, point, n_pos, n_labels, pairs with a gradient
            for b in range(ddp.rank, B, ddp.world):
                rng, ss, k = sampler.draw(it * B + b)
                s = sample(ss, k, rng, cfg, reg)
                s = TrainSample(s.src.to(cfg.device), s.tgt.to(cfg.device), s.T.to(cfg.device),
                                s.overlaps.to(cfg.device), s.overlap, s.name)
                loss, rec = compute_loss(net, s, cfg.point_pairs, cfg.point_loss_weight, radius)
                ok = bool(loss.requires_grad and torch.isfinite(loss))
                if ok:
                    (loss / B).backward()
                sums += torch.tensor([rec.total, rec.circle, rec.point, rec.n_pos, rec.n_point_labels, float(ok)],
                                     dtype=torch.float64)
            ddp.sum_grads(params)
            sums = ddp.sum_(sums.to(ddp.device)).cpu()
            if sums[5] > 0:
                if cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
                opt.step()
            rec = LossRecord(float(sums[0] / B), float(sums[1] / B), float(sums[2] / B), int(sums[3]), int(sums[4]))
            it += 1
            if it % cfg.epoch_length == 0:
                sched.step()
            elapsed += time.perf_counter() - t_it
            if logger is not None:
                logger.loss(it, sched.get_last_lr()[0], rec, elapsed)
            bar.update(1)
            bar.set_postfix(loss=f"{rec.total:.3f}", circle=f"{rec.circle:.3f}", point=f"{rec.point:.3f}",
                            best_rr="-" if best is None else f"{best.rr:.2f}")
            now = time.perf_counter()
            over = cfg.max_minutes > 0 and (now - t_session) / 60 >= cfg.max_minutes
            do_val = (now - t_val) / 60 >= cfg.val_minutes or it == cfg.iterations or over
            do_ck = (now - t_ck) / 60 >= cfg.checkpoint_minutes or it == cfg.iterations or over
            do_val, do_ck, over = ddp.decide([do_val, do_ck, over])
            if do_val and ddp.main:
                v = validate(net, val, keep, cfg, reg)
                logger.val(it, v)
                log(f"\nvalidation @ {it}: RR {v.rr:.3f} (10-30%: {v.rr_lo:.3f} n={v.n_lo}, >=30%: {v.rr_hi:.3f} "
                    f"n={v.n_hi}), IR {v.ir:.3f}, FMR {v.fmr:.3f} ({v.seconds:.0f} s)")
                if v.better_than(best):
                    best = v
                    ship(v)
            if do_val:
                t_val = time.perf_counter()
            if do_ck and ddp.main:
                checkpoint.save(last_path, payload())
            if do_ck:
                t_ck = time.perf_counter()
            if over:
                log(f"\nstopping after {cfg.max_minutes} minutes (resume with --resume)")
                break
    finally:
        bar.close()
        if logger is not None:
            logger.close()
    if ddp.main:
        checkpoint.save(last_path, payload())
    ddp.barrier()
    ddp.close()
    return {"iteration": it, "best": None if best is None else dataclasses.asdict(best), "last": str(last_path),
            "best_path": str(best_path), "trainable_parameters": n_trainable, "elapsed_s": elapsed}
