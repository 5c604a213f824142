"""Calibrates and checks the confidence behind ``RegistrationResult.success`` (issue #21).

``confidence`` must be a probability that the coarse pose is correct (RRE < 15 deg and RTE < 30 cm;
also reported at the paper's RMSE < 0.2 m), and ``success`` = confidence >= a threshold must hold at
every overlap: a correct pose at 10-30% overlap is called registered, a wrong one or one of two clouds
that do not overlap is not. Three steps, each resumable from its JSON:

1. ``--collect SPLIT``: run each matcher (coarse stage only, ``matcher_fallback`` off, so a row says
   what that matcher did) on the split's pairs and record the pose's :class:`Evidence` (what the
   confidence reads, no ground truth) and, from the ground truth, whether the pose is correct.
   - ``select`` (fits the model, chooses the thresholds): 7-Scenes frames 400-449 (all > 45% overlap),
     pairs of one of them with a frame of 0-399 at 10-30% overlap, synthetic seeds 5000-5999 at 0.15 /
     0.25 / 0.4 overlap; no-overlap pairs: 7-Scenes frames < 450 with < 1% overlap,
     unrelated synthetic rooms (seeds 5100+ vs 5200+), 7-Scenes frames against synthetic rooms.
   - ``report`` (nothing here chose anything): 7-Scenes frames 450-499 (and, at 10-30%, one of them with a
     frame of 0-399), the unseen-scene pairs
     (ICL-NUIM, Open3D fragments), synthetic seeds >= 9000 (and 9100-9102, rooms where a slide along
     plain walls is ambiguous); no-overlap pairs: 7-Scenes frames >= 450 against far frames (< 1%
     overlap), against the ICL-NUIM / Open3D clouds, unrelated synthetic rooms (9100+ vs 9200+).
   With ``--fine`` every pose is also refined (the fine stage, its rule-out at 0) and the row holds the
   evidence read again at the refined pose, whether that pose is correct, and both poses.
2. ``--fit ROWS.json --out FILE``: logistic models per matcher on the select rows (without the free
   space, and with it where the rows' clouds carry their viewpoint), the success threshold (the lowest at
   which at most 1% of wrong poses and no no-overlap pair pass, pooled over the matchers and over every
   row with and without its free space) and the fine stage's rule-out (the confidence 99% of correct
   poses reach), written with their provenance (``gegs/weights/confidence.json`` is the shipped one). On
   ``--fine`` rows also models of the evidence at the refined pose (``--final both|free_space|none``),
   the threshold chosen on the confidence a user then gets. ``--drop`` leaves features out.
   ``--cv ROWS.json``: the same choices by grouped 5-fold cross-validation on select (how they were made).
   ``--refresh-free-space ROWS.json SPLIT``: the free space read again at the rows' poses for several
   silhouette reaches (no registration runs); ``--reach R`` then fits / reports / cross-validates with it.
3. ``--report ROWS.json [--model FILE]``: per matcher and overlap bin (>= 30%, 10-30%, below 10%,
   none): correct poses called registered, wrong poses called registered, no-overlap pairs called
   registered, the expected calibration error (ECE, 10 bins) and a reliability table (predicted vs
   observed); ``--png`` draws the reliability diagram.

    python benchmarks/success_gate.py                  # collect both splits, fit on select, report on report
    python benchmarks/success_gate.py --quick          # a fifth of the pairs (a smoke run, not a result)
    python benchmarks/success_gate.py --collect report --json out/gate_report.json
    python benchmarks/success_gate.py --report out/gate_report.json --model my_confidence.json
    python benchmarks/success_gate.py --cv benchmarks/results/gate_select_fine.json   # the choices, on select
    python benchmarks/success_gate.py --fit benchmarks/results/gate_select_fine.json --final free_space \
        --drop log_free_space --out gegs/weights/confidence.json                       # the shipped calibration

To recalibrate on your own data: collect rows on pairs with ground truth (the ``collect`` function
takes any ``(group, Pair)`` iterable: a group starting with ``neg`` marks a pair without overlap), fit,
and pass the file as ``estimator.confidence_model`` (``gegs register --config``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from learned_vs_fpfh import rgbd_pairs, unseen_pairs  # noqa: E402

from gegs import metrics  # noqa: E402
from gegs.config import RegistrationConfig  # noqa: E402
from gegs.data import shared_data_dir  # noqa: E402
from gegs.geometry.neighbors import overlap_ratio  # noqa: E402
from gegs.geometry.se3 import displacement_rms  # noqa: E402
from gegs.pipeline import Pipeline  # noqa: E402
from gegs.registration.confidence import ConfidenceModel, Evidence, fit_logistic  # noqa: E402
from gegs.types import Pair  # noqa: E402

BINS = (">=30%", "10-30%", "<10%", "none")
SEVEN = ("7scenes_redkitchen", "seq_0_499")


# ------------------------------------------------------------------------------------------------ pairs
def _synth(seed: int, overlap: float):
    from gegs.data.synthetic import make_pair
    from gegs.errors import ConfigError

    try:
        return make_pair(overlap=overlap, seed=seed)
    except ConfigError:  # this seed's camera paths cannot reach the overlap: not a pair
        return None


def _no_overlap_7s(root: Path, n: int, pick, seed: int):
    """7-Scenes frame pairs with < 1% overlap: the same kitchen seen from elsewhere (the hardest case)."""
    from gegs.data.rgbd import RGBDSequence, make_pair

    seq = RGBDSequence.detect(root.joinpath(*SEVEN))
    frames = list(seq.frames)
    rng = np.random.default_rng(seed)
    found = tries = 0
    while found < n and tries < 30 * n:
        tries += 1
        a, b = pick(rng, frames)
        p = make_pair(seq, a, b)
        if max(p.meta["overlap_src"], p.meta["overlap_tgt"]) < 0.01:
            found += 1
            yield "neg 7S far frames", Pair(p.src, p.tgt, None, {}, f"7S {a}-{b} (no overlap)")


def _low_overlap_7s(root: Path, firsts, seconds, group: str):
    """Kitchen pairs at 10-30% overlap. Within 400-449 (and mostly within 450-499) the camera hardly
    moves (every pair overlaps > 45%), so real low-overlap pairs take one frame from 0-399, the training
    range: the network has seen that frame (among its own neighbours), never this pair."""
    from gegs.data.rgbd import RGBDSequence, make_pair

    seq = RGBDSequence.detect(root.joinpath(*SEVEN))
    for a in firsts:
        for b in seconds:
            if a in seq.frames and b in seq.frames:
                p = make_pair(seq, a, b)
                if 0.1 <= min(p.meta["overlap_src"], p.meta["overlap_tgt"]) < 0.3:
                    yield group, p


PARTS = ("7s", "7s-low", "synth", "neg")


def select_pairs(root: Path, quick: bool = False, parts=PARTS):
    """The calibration split: fits the model and chooses the thresholds (``parts``: which of
    :data:`PARTS` to make)."""
    k = 5 if quick else 1
    if "7s" in parts:  # every pair overlaps > 45% here
        yield from list(rgbd_pairs(root.joinpath(*SEVEN), "7S", frames=list(range(400, 450)), stride=4))[::k]
    if "7s-low" in parts:
        yield from _low_overlap_7s(root, range(160, 400, 40 if quick else 20), range(400, 450, 5),
                                   "7S low (0-399 x 400-449)")
    if "synth" in parts:
        for s in range(5000, 5000 + (4 if quick else 20)):
            for ov in (0.15, 0.25, 0.4):
                p = _synth(s, ov)
                if p is not None:
                    yield "synth", p
    if "neg" not in parts:
        return
    yield from _no_overlap_7s(root, 6 if quick else 30, lambda rng, fr: (int(x) for x in rng.choice(
        [f for f in fr if f < 450], 2, replace=False)), seed=1)
    for j in range(2 if quick else 10):
        a, b = _synth(5100 + j, 0.4), _synth(5200 + j, 0.4)
        if a is not None and b is not None:
            yield "neg synth rooms", Pair(a.src, b.tgt, None, {}, f"synth {5100 + j} vs {5200 + j}")
    from gegs.data.rgbd import RGBDSequence, make_pair
    seq = RGBDSequence.detect(root.joinpath(*SEVEN))
    for j, f in enumerate(range(400, 450, 25 if quick else 5)):
        s = _synth(5300 + j, 0.4)
        if s is not None:
            p = make_pair(seq, f, f + 3)
            yield "neg 7S vs synth", Pair(p.src, s.tgt, None, {}, f"7S {f} vs synth {5300 + j}")


def report_pairs(root: Path, quick: bool = False, parts=PARTS):
    """The report split: nothing here chose a model, a threshold or a design."""
    from gegs.data.pairs import load_pair
    from gegs.data.rgbd import RGBDSequence, make_pair

    k = 5 if quick else 1
    if "7s" in parts:  # every pair overlaps > 30% here (at this stride)
        yield from list(rgbd_pairs(root.joinpath(*SEVEN), "7S", frames=list(range(450, 500)), stride=4))[::k]
        yield from list(unseen_pairs(root, max_icl=40))[::k]
    if "7s-low" in parts:
        yield from _low_overlap_7s(root, range(0, 400, 40 if quick else 20), range(455, 500, 10),
                                   "7S low (0-399 x 450-499)")
    if "synth" in parts:
        for s in range(9000, 9000 + (4 if quick else 20)):
            for ov in (0.15, 0.4):
                p = _synth(s, ov)
                if p is not None:
                    yield "synth", p
        for s in (9100, 9101, 9102):
            p = _synth(s, 0.4)
            if p is not None:
                yield "synth ambiguous", p
    if "neg" not in parts:
        return
    yield from _no_overlap_7s(root, 6 if quick else 30, lambda rng, fr: (
        int(rng.choice([f for f in fr if f >= 450])), int(rng.choice(fr))), seed=2)
    seq = RGBDSequence.detect(root.joinpath(*SEVEN))
    others = [load_pair(f) for f in sorted((root / "pairs").glob("*.npz")) if f.name.startswith(("icl_", "open3d_"))]
    for j, f in enumerate(range(450, 495, 25 if quick else 5)):
        o = others[j % len(others)]
        p = make_pair(seq, f, f + 3)
        yield "neg cross-scene", Pair(p.src, o.tgt, None, {}, f"7S {f} vs {o.name}")
        yield "neg cross-scene", Pair(o.src, p.tgt, None, {}, f"{o.name} vs 7S {f}")
    for j in range(2 if quick else 10):
        a, b = _synth(9100 + j, 0.4), _synth(9200 + j, 0.4)
        if a is not None and b is not None:
            yield "neg synth rooms", Pair(a.src, b.tgt, None, {}, f"synth {9100 + j} vs {9200 + j}")


# ---------------------------------------------------------------------------------------------- collect
def overlap_of(pair: Pair) -> float | None:
    m = pair.meta or {}
    if "overlap_src" in m:
        return float(min(m["overlap_src"], m["overlap_tgt"]))
    if pair.T_gt is None:
        return None
    return float(min(overlap_ratio(pair.src.xyz, pair.tgt.xyz, pair.T_gt)))


def bin_of(o: float | None) -> str:
    return "none" if o is None else ">=30%" if o >= 0.3 else "10-30%" if o >= 0.1 else "<10%"


def pose_rmse(T: np.ndarray, T_gt: np.ndarray, xyz: np.ndarray) -> float:
    """RMS distance between the source points moved by the estimate and by the truth (m)."""
    return displacement_rms(T, T_gt, xyz[:: max(1, len(xyz) // 5000)])


def pipelines(matchers: list[str], fine: bool = False) -> dict[str, Pipeline]:
    """Coarse stage only, or (``fine``) with the fine stage refining every pose (the rule-out at 0), so a
    row also holds the evidence at the refined pose (``details.evidence_final``)."""
    pipes = {}
    for m in matchers:
        cfg = RegistrationConfig()
        cfg.matcher, cfg.fine.enabled, cfg.matcher_fallback = m, fine, False
        if fine:  # the shipped model's verdict is recorded too; no row reads it
            cfg.estimator.fine_min_confidence = 0.0
        else:
            cfg.estimator.gate = "thresholds"  # the evidence is recorded either way; no model is needed to collect
        pipes[m] = Pipeline(cfg)
    return pipes


def _correct(T, pair) -> dict:
    rre, rte = metrics.rre(T, pair.T_gt), metrics.rte(T, pair.T_gt)
    rmse = pose_rmse(T, pair.T_gt, pair.src.xyz)
    return {"rre": rre, "rte": rte, "rmse": rmse, "correct": bool(rre < 15 and rte < 0.3), "correct_rmse": bool(rmse < 0.2)}


def collect(matchers: list[str], sources, path: Path, split: str, fine: bool = False) -> list[dict]:
    """Rows (one per pair and matcher), saved to ``path`` as they come; pairs already there are skipped.
    With ``fine`` each row also holds the refined pose's evidence and correctness (``*_final``) and both
    poses (``T_coarse``, ``T_final``), so a later evidence can be read again without re-running."""
    rows = json.loads(path.read_text())["rows"] if path.is_file() else []
    done = {(r["pair"], r["matcher"]) for r in rows}
    pipes = pipelines(matchers, fine)
    t0 = time.perf_counter()
    for k, (group, pair) in enumerate(sources):
        o = None
        for m, pipe in pipes.items():
            if (pair.name, m) in done:
                continue
            o = overlap_of(pair) if o is None and pair.T_gt is not None else o
            res = pipe.run(pair)
            row = {"split": split, "group": group, "pair": pair.name, "matcher": m, "overlap": o,
                   "bin": "none" if group.startswith("neg") else bin_of(o), "evidence": res.details["evidence"],
                   "seconds": res.timings.get("total", 0.0), "T_coarse": np.asarray(res.coarse_transform).tolist()}
            if fine:  # (the evidence holds the free space where the pipeline reads it: estimator.free_space)
                row.update(evidence_final=res.details.get("evidence_final", res.details["evidence"]),
                           T_final=np.asarray(res.transform).tolist())
            if pair.T_gt is not None:
                row.update(_correct(res.coarse_transform, pair))
                if fine:
                    row.update({f"{k}_final": v for k, v in _correct(res.transform, pair).items()})
            else:
                row.update(correct=False, correct_rmse=False)
                if fine:
                    row.update(correct_final=False, correct_rmse_final=False)
            rows.append(row)
        if k % 10 == 0:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"rows": rows}))
            print(f"{split}: {k + 1} pairs, {len(rows)} rows, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    path.write_text(json.dumps({"rows": rows}))
    return rows


def refresh_free_space(path: Path, split: str, reaches=(0, 1, 2, 4), quick: bool = False) -> list[dict]:
    """Read the free space again at each row's coarse and refined poses (``T_coarse``, ``T_final``) for
    several silhouette reaches (:mod:`gegs.registration.visibility`), without registering again: the
    split's pairs are rebuilt (the same generators, matched by name) and each row gets
    ``free_space_by_reach`` {reach: [coarse, refined]} (NaN where the clouds carry no viewpoint) and its
    evidence the value at the library's default reach."""
    from gegs.registration.visibility import REACH, FreeSpace

    rows = json.loads(path.read_text())["rows"]
    by_pair: dict[str, list[dict]] = {}
    for r in rows:
        by_pair.setdefault(r["pair"], []).append(r)
    root = shared_data_dir()
    t0 = time.perf_counter()
    for k, (_, pair) in enumerate((select_pairs if split == "select" else report_pairs)(root, quick)):
        known = pair.src.sensor is not None and pair.tgt.sensor is not None  # as FreeSpace.of(pair) decides
        for reach in reaches:
            fs = FreeSpace(pair.src.xyz, pair.tgt.xyz, pair.src.sensor, pair.tgt.sensor, reach=reach) if known else None
            for r in by_pair.get(pair.name, []):
                vals = [float(fs(np.array(r[T]))) if fs is not None and T in r else float("nan")
                        for T in ("T_coarse", "T_final")]
                r.setdefault("free_space_by_reach", {})[str(reach)] = [None if not np.isfinite(v) else v for v in vals]
                if reach == REACH:
                    r["evidence"]["free_space"] = vals[0] if np.isfinite(vals[0]) else None
                    if "evidence_final" in r:
                        r["evidence_final"]["free_space"] = vals[1] if np.isfinite(vals[1]) else None
        if k % 20 == 0:
            print(f"{split}: {k + 1} pairs, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    missing = [r["pair"] for r in rows if "free_space_by_reach" not in r]
    if missing:
        raise SystemExit(f"{len(missing)} rows' pairs were not rebuilt (e.g. {missing[0]}): a different split?")
    path.write_text(json.dumps({"rows": rows}))
    return rows


def use_reach(rows: list[dict], reach: int) -> list[dict]:
    """The rows with their evidence's free space at another reach (from ``free_space_by_reach``)."""
    out = []
    for r in rows:
        v = r.get("free_space_by_reach", {}).get(str(reach))
        if v is None:
            raise SystemExit(f"row {r['pair']}: no free space at reach {reach} (run --refresh-free-space)")
        r = {**r, "evidence": {**r["evidence"], "free_space": v[0]}}
        if "evidence_final" in r:
            r["evidence_final"] = {**r["evidence_final"], "free_space": v[1]}
        out.append(r)
    return out


# -------------------------------------------------------------------------------------------------- fit
def evidence(row: dict, final: bool = False) -> Evidence:
    """The row's evidence. Rows collected before the pipeline read the free space itself (2026-12-22)
    hold it beside the evidence (``free_space``, ``free_space_final``, measured on every pair as if its
    clouds were camera-frame scans): it is taken where the pipeline now reads it (both clouds carry their
    viewpoint: every source here but the Open3D fragments, see :func:`camera_frame`) and NaN elsewhere.
    (Those rows measured the coarse free space after the Gaussian registration, the pipeline at the
    estimator's pose it judges; the two differ by that stage's few-centimetre step.)"""
    d = dict(row["evidence_final" if final else "evidence"])
    if "free_space" not in d:  # (hide_free_space sets it to None: kept)
        v = row.get("free_space_final" if final else "free_space")
        d["free_space"] = float(v) if v is not None and camera_frame(row) else None
    return Evidence.from_json(d)


def camera_frame(row: dict) -> bool:
    """Both clouds of the row's pair are scans that carry their viewpoint: all but the Open3D fragments
    (fused, in a world frame), whose pair file says nothing of a camera."""
    return "open3d" not in (row["pair"] + " " + row["group"]).lower()


def has_final(rows: list[dict]) -> bool:
    """Rows collected with the fine stage (``--fine``): they hold the evidence at the refined pose."""
    return bool(rows) and all("evidence_final" in r for r in rows)


def _logistic_per_matcher(rows: list[dict], final: bool, l2: float, drop: tuple = ()) -> dict:
    names = [f for f in evidence(rows[0], final).features() if f not in drop]
    y_key = "correct_final" if final else "correct"
    models = {}
    for m in dict.fromkeys(r["matcher"] for r in rows):
        rs = [r for r in rows if r["matcher"] == m]
        X = np.array([[evidence(r, final).features()[f] for f in names] for r in rs])
        y = np.array([r[y_key] for r in rs], dtype=float)
        models[m] = fit_logistic(X, y, names, l2=l2).__dict__
    return models


FREE_SPACE = ("free_space", "log_free_space")


def hide_free_space(rows: list[dict]) -> list[dict]:
    """The rows as a user whose clouds carry no viewpoint (a fused map, a plain file) would have them."""
    out = []
    for r in rows:
        r = {**r, "free_space": None, "free_space_final": None}
        for k in ("evidence", "evidence_final"):
            if k in r:
                r[k] = {**r[k], "free_space": None}
        out.append(r)
    return out


def fit(rows: list[dict], source: str, l2: float = 1.0, drop: tuple = (), final: bool | str | None = None
        ) -> ConfidenceModel:
    """The coarse models per matcher, without the free space and (where rows have it) with it; on
    ``--fine`` rows also the models of the evidence at the refined pose. The success threshold on the
    confidence a user gets (the final one where there is one), the rule-out on the coarse one (it decides
    whether the fine stage runs); both chosen over every row twice, as it is and with its free space
    hidden, so one threshold holds for clouds with and without a viewpoint. ``drop``: features left out
    (``free_space``: no free-space models); ``final``: which models of the refined pose (None / True:
    both, with and without the free space; ``'free_space'``: only with it, so clouds without a viewpoint
    keep their coarse verdict; False: none)."""
    fs_final_only = final == "free_space"
    final = has_final(rows) if final is None else bool(final) and has_final(rows)
    plain = tuple(drop) + FREE_SPACE
    known = [r for r in rows if np.isfinite(evidence(r).free_space)]
    with_fs = bool(known) and not set(FREE_SPACE) <= set(drop)
    models = _logistic_per_matcher(rows, False, l2, plain)
    data = {"models": models, "default": "fpfh" if "fpfh" in models else next(iter(models)), "threshold": 0.5,
            "rule_out": 0.1}
    if with_fs:
        data["free_space_models"] = _logistic_per_matcher(known, False, l2, tuple(drop))
    if final:
        if not fs_final_only:
            data["final_models"] = _logistic_per_matcher(rows, True, l2, plain)
        known_final = [r for r in rows if np.isfinite(evidence(r, True).free_space)]
        if with_fs and known_final:
            data["free_space_final_models"] = _logistic_per_matcher(known_final, True, l2, tuple(drop))
    model = ConfidenceModel(data)
    views = rows + hide_free_space(rows) if with_fs else rows
    p0, c0 = predict(model, views), np.array([r["correct"] for r in views])
    model.rule_out = float(np.floor(100 * (np.percentile(p0[c0], 1) if c0.any() else 0.1)) / 100)
    p, correct = users_view(model, views)
    neg = np.array([r["bin"] == "none" for r in views])
    wrong = ~correct & ~neg  # wrong poses of overlapping pairs (the report's column); no-overlap ones apart
    grid = np.round(np.arange(0.05, 1.0, 0.01), 2)
    ok = [t for t in grid if (p[wrong] >= t).mean() <= 0.01 and not (p[neg] >= t).any()]
    model.threshold = float(ok[0]) if ok else 0.99
    model.rule_out = float(np.clip(model.rule_out, 0.01, model.threshold))
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        commit = ""
    model.provenance = {
        "fitted": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "by": "benchmarks/success_gate.py --fit",
        "rows": source, "commit": commit, "l2": l2, "dropped_features": list(drop), "criterion": "correct = RRE < 15 deg and RTE < 30 cm",
        "threshold_rule": "lowest threshold at which <= 1% of wrong poses of overlapping pairs and no no-overlap "
                          "pair pass (pooled over the matchers"
                          + (", every row with and without its free space)" if with_fs else ")")
                          + ("; on the confidence at the refined pose where a model reads it" if final else ""),
        "rule_out_rule": "the 1st percentile of correct coarse poses' confidence (the fine stage runs from there)",
        "counts": {m: {"rows": sum(r["matcher"] == m for r in rows), "correct": sum(r["matcher"] == m and r["correct"]
                                                                                    for r in rows),
                       "no_overlap": sum(r["matcher"] == m and r["bin"] == "none" for r in rows)}
                   for m in models},
        "groups": sorted({r["group"] for r in rows}),
    }
    return model


def predict(model: ConfidenceModel, rows: list[dict], final: bool = False) -> np.ndarray:
    """Each row's confidence (``final``: of the refined pose's evidence; NaN where no family reads it)."""
    return np.array([model(evidence(r, final), r["matcher"], final=final)[0]
                     if model.family(evidence(r, final), final) is not None else np.nan for r in rows])


def users_view(model: ConfidenceModel, rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(confidence, correct) as the pipeline gives them: on ``--fine`` rows, a pose whose coarse confidence
    is below the rule-out is not refined (its confidence and pose stay the coarse ones); every other one
    is judged after refinement where a family of the calibration reads the refined pose's evidence
    (:meth:`ConfidenceModel.family`), else at the coarse pose (its pose still the refined one: the
    coarse verdict stands for it)."""
    p0, c0 = predict(model, rows), np.array([r["correct"] for r in rows])
    if not (has_final(rows) and model.reads_the_fine_pose):
        return p0, c0
    refined = p0 >= model.rule_out
    judged = np.array([model.family(evidence(r, True), final=True) is not None for r in rows])
    p1 = np.array([model(evidence(r, True), r["matcher"], final=True)[0] if j else p for r, j, p in zip(rows, judged, p0)])
    c1 = np.array([r["correct_final"] for r in rows])
    return np.where(refined & judged, p1, p0), np.where(refined, c1, c0)


# ----------------------------------------------------------------------------------------------- report
ece = metrics.expected_calibration_error


def cross_validate(rows: list[dict], folds: int = 5, **fit_args) -> str:
    """How a calibration choice (``fit_args``: ``drop``, ``final``, ``l2``) does on pairs it was not fitted
    on, *within* the select split, so choices are made without the report split: the pairs are dealt into
    ``folds`` groups (both matchers' rows of a pair together); each group is judged by the model (and
    threshold) fitted on the others; the pooled verdicts per bin, as :func:`report` counts them."""
    pairs = sorted({r["pair"] for r in rows})
    fold_of = {p: k % folds for k, p in enumerate(np.random.default_rng(0).permutation(pairs))}
    p_all = np.zeros(len(rows))
    y_all = np.zeros(len(rows), bool)
    passed = np.zeros(len(rows), bool)
    for k in range(folds):
        test = np.array([fold_of[r["pair"]] == k for r in rows])
        model = fit([r for r, t in zip(rows, test) if not t], "cv", **fit_args)
        held = [r for r, t in zip(rows, test) if t]
        p, y = users_view(model, held)
        p_all[test], y_all[test], passed[test] = p, y, p >= model.threshold
    b = np.array([r["bin"] for r in rows])
    m = np.array([r["matcher"] for r in rows])
    cells = []
    for name in (">=30%", "10-30%"):
        k = b == name
        cells += [_rate(k & y_all, passed), _rate(k & ~y_all, passed)]
    cells.append(_rate(b == "none", passed))
    eces = [f"{ece(p_all[m == x], y_all[m == x]):.3f}" for x in dict.fromkeys(m)]
    return " | ".join(cells) + f" | {ece(p_all, y_all):.3f} ({', '.join(eces)}) |"


def _rate(mask: np.ndarray, passed: np.ndarray) -> str:
    return f"{passed[mask].mean():.1%} ({int(passed[mask].sum())}/{int(mask.sum())})" if mask.any() else "-"


def report(rows: list[dict], model: ConfidenceModel, png: str = "") -> str:
    """The tables of the confidence a user gets: at the refined pose on ``--fine`` rows with a model that
    reads it (the pose and its correctness after the fine stage), else at the coarse pose."""
    final = has_final(rows) and model.reads_the_fine_pose
    out = [f"threshold {model.threshold:.2f} (success = confidence >= it), fine stage from {model.rule_out:.2f}; "
           + ("the confidence at the refined pose (the coarse one where the fine stage is ruled out)" if final
              else "the confidence at the coarse pose")]
    p_all, y_all = users_view(model, rows)
    if final:
        refined = predict(model, rows) >= model.rule_out
        y2_all = np.array([r["correct_rmse_final" if k else "correct_rmse"] for r, k in zip(rows, refined)])
    else:
        y2_all = np.array([r["correct_rmse"] for r in rows])
    for m in dict.fromkeys(r["matcher"] for r in rows):
        sel = np.array([r["matcher"] == m for r in rows])
        rs = [r for r in rows if r["matcher"] == m]
        p, y, y2 = p_all[sel], y_all[sel], y2_all[sel]
        b = np.array([r["bin"] for r in rs])
        passed = p >= model.threshold
        out += [f"\n## {m} ({len(rs)} runs; correct = RRE < 15 deg and RTE < 30 cm)",
                "| bin | runs | correct | correct called registered | wrong called registered | "
                "no-overlap called registered | ECE | ECE (RMSE < 0.2 m) |", "|---|---|---|---|---|---|---|---|"]
        for name in BINS + ("all",):
            k = np.ones(len(rs), bool) if name == "all" else b == name
            if not k.any():
                continue
            neg = k & (b == "none")
            out.append(f"| {name} | {int(k.sum())} | {int(y[k].sum())} | {_rate(k & y, passed)} | "
                       f"{_rate(k & ~y & (b != 'none'), passed)} | {_rate(neg, passed)} | {ece(p[k], y[k]):.3f} | "
                       f"{ece(p[k], y2[k]):.3f} |")
        out += ["", "reliability (all bins): | predicted | runs | observed correct |", "|---|---|---|"]
        edges = np.linspace(0, 1, 11)
        for lo, hi in zip(edges[:-1], edges[1:]):
            k = (p >= lo) & ((p < hi) if hi < 1 else (p <= hi))
            if k.any():
                out.append(f"| {lo:.1f}-{hi:.1f} (mean {p[k].mean():.2f}) | {int(k.sum())} | {y[k].mean():.2f} |")
    if png:
        _plot(rows, p_all, y_all, png)
        out.append(f"\nreliability diagram: {png}")
    return "\n".join(out)


def _plot(rows, p_all, y_all, png: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot([0, 1], [0, 1], "k:", lw=1)
    for m in dict.fromkeys(r["matcher"] for r in rows):
        sel = np.array([r["matcher"] == m for r in rows])
        p, y = p_all[sel], y_all[sel]
        k = np.minimum((p * 10).astype(int), 9)
        xs = [p[k == b].mean() for b in range(10) if (k == b).any()]
        ys = [y[k == b].mean() for b in range(10) if (k == b).any()]
        ax.plot(xs, ys, "o-", label=m)
    ax.set(xlabel="predicted confidence", ylabel="observed fraction correct", title="reliability (report split)")
    ax.legend()
    Path(png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100, bbox_inches="tight")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--collect", choices=("select", "report"))
    ap.add_argument("--json", default="", help="rows file (default out/gate_SPLIT.json)")
    ap.add_argument("--fit", default="", help="fit on these rows")
    ap.add_argument("--out", default="", help="--fit: write the model here (default: print only)")
    ap.add_argument("--drop", default="", help="--fit: leave these features out (comma-separated)")
    ap.add_argument("--final", choices=("both", "free_space", "none"), default="both",
                    help="--fit: models of the refined pose: with and without the free space, only with it, none")
    ap.add_argument("--l2", type=float, default=1.0, help="--fit: L2 penalty on the standardized weights")
    ap.add_argument("--report", default="", help="report on these rows")
    ap.add_argument("--cv", default="", help="cross-validate the calibration choices on these (select) rows")
    ap.add_argument("--refresh-free-space", nargs=2, metavar=("ROWS", "SPLIT"),
                    help="read the free space again at the rows' poses for several reaches (no registration)")
    ap.add_argument("--reach", type=int, default=None,
                    help="--fit / --report / --cv: the free space at this reach (rows from --refresh-free-space)")
    ap.add_argument("--model", default="", help="the calibration to report (default the shipped one)")
    ap.add_argument("--png", default="", help="--report: also draw the reliability diagram here")
    ap.add_argument("--hide-free-space", action="store_true",
                    help="--report / --cv: as for clouds that carry no viewpoint (the free space not known)")
    ap.add_argument("--quick", action="store_true", help="a fifth of the pairs (a smoke run, not a result)")
    ap.add_argument("--matchers", default="fpfh,learned")
    ap.add_argument("--fine", action="store_true",
                    help="--collect: refine every pose and record the evidence at the refined pose too")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"--collect: which pairs ({', '.join(PARTS)})")
    args = ap.parse_args()
    matchers = args.matchers.split(",")
    if args.refresh_free_space:
        refresh_free_space(Path(args.refresh_free_space[0]), args.refresh_free_space[1], quick=args.quick)
        return 0

    def read(path: str) -> list[dict]:
        rows = json.loads(Path(path).read_text())["rows"]
        return use_reach(rows, args.reach) if args.reach is not None else rows

    if args.fit:
        model = fit(read(args.fit), args.fit, args.l2,
                    tuple(f for f in args.drop.split(",") if f),
                    {"both": None, "free_space": "free_space", "none": False}[args.final])
        text = json.dumps(model.to_json(), indent=1)
        if args.out:
            Path(args.out).write_text(text + "\n")
            print(f"wrote {args.out}: threshold {model.threshold:.2f}, rule-out {model.rule_out:.2f}")
        else:
            print(text)
        return 0
    if args.cv:
        rows = read(args.cv)
        rows = hide_free_space(rows) if args.hide_free_space else rows
        print(f"{args.cv}: 5-fold cross-validation by pair (both matchers pooled)\n")
        print("| choice | >= 30%: correct called registered | wrong called registered | 10-30%: correct | wrong "
              "| no-overlap called registered | ECE (per matcher) |\n|---|---|---|---|---|---|---|")
        lin, log = ("log_free_space",), ("free_space",)  # which form of the free space is left out
        for label, kw in (("coarse evidence, no free space", dict(drop=FREE_SPACE, final=False)),
                          ("coarse evidence + free space", dict(drop=lin, final=False)),
                          ("coarse evidence + log free space", dict(drop=log, final=False)),
                          ("refined-pose evidence, no free space", dict(drop=FREE_SPACE)),
                          ("refined-pose evidence + free space", dict(drop=lin)),
                          ("refined-pose evidence + log free space", dict(drop=log)),
                          ("refined-pose evidence with free space only", dict(drop=lin, final="free_space"))):
            print(f"| {label} | " + cross_validate(rows, l2=args.l2, **kw))
        return 0
    if args.report:
        model = ConfidenceModel.load(args.model or None)
        rows = read(args.report)
        print(report(hide_free_space(rows) if args.hide_free_space else rows, model, args.png))
        return 0
    root = shared_data_dir()
    if root is None:
        print("the shared data folder was not found (GEGS_SHARED_DATA)", file=sys.stderr)
        return 2
    splits = [args.collect] if args.collect else ["select", "report"]
    files = {}
    for split in splits:
        files[split] = Path(args.json or f"out/gate_{split}{'_quick' if args.quick else ''}.json")
        parts = tuple(args.parts.split(","))
        src = (select_pairs if split == "select" else report_pairs)(root, args.quick, parts)
        collect(matchers, src, files[split], split, args.fine)
    if args.collect:
        return 0
    model_path = Path(args.out or f"out/confidence{'_quick' if args.quick else ''}.json")
    model = fit(json.loads(files["select"].read_text())["rows"], str(files["select"]))
    model_path.write_text(json.dumps(model.to_json(), indent=1) + "\n")
    print(f"fitted on the select split -> {model_path}")
    print(report(json.loads(files["report"].read_text())["rows"], model, args.png))
    return 0


if __name__ == "__main__":
    sys.exit(main())
