"""The ``gegs`` command line: ``info``, ``synth``, ``register``.

Errors the user can fix print one line (``gegs: error: ...``) and exit with status 2; nothing prints a
traceback unless ``GEGS_DEBUG=1`` is set.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from gegs.errors import GegsError, InputError


def _fmt_T(T: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v: .9f}" for v in row) for row in np.asarray(T))


def _is_pair_file(path: Path) -> bool:
    if path.suffix.lower() != ".npz" or not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as d:
            return "src_xyz" in d.files and "tgt_xyz" in d.files
    except Exception:
        return False


def load_inputs(paths: list[str], gt: str | None = None):
    """One pair npz, or a source and a target cloud in any readable format -> Pair."""
    from gegs.data.pairs import load_pair
    from gegs.io import read_cloud, read_transform
    from gegs.types import Pair

    if len(paths) == 1:
        p = Path(paths[0])
        if not _is_pair_file(p):
            raise InputError(p, "one input must be a pair .npz (src_xyz, tgt_xyz, ...)",
                             expected="PAIR.npz or SRC TGT", got=p.name)
        pair = load_pair(p)
    elif len(paths) == 2:
        src, tgt = read_cloud(paths[0]), read_cloud(paths[1])
        pair = Pair(src, tgt, None, {"src_file": str(paths[0]), "tgt_file": str(paths[1])},
                    name=f"{Path(paths[0]).stem}_to_{Path(paths[1]).stem}")
    else:
        raise InputError(None, "register takes a pair .npz or two clouds", expected="1 or 2 files",
                         got=f"{len(paths)} files")
    if gt is not None:
        pair.T_gt = read_transform(gt)
    return pair


# ----------------------------------------------------------------------------------------- info
def cmd_info(args: argparse.Namespace) -> int:
    from gegs.io import describe, read_cloud

    path = Path(args.file)
    if _is_pair_file(path):
        from gegs.data.pairs import load_pair, pair_summary

        pair = load_pair(path)
        out = {"pair": pair_summary(pair), "src": describe(pair.src), "tgt": describe(pair.tgt),
               "T_gt": None if pair.T_gt is None else pair.T_gt.tolist()}
    else:
        out = describe(read_cloud(path))
    if args.json:
        print(json.dumps(out, indent=2, default=_json_default))
    else:
        _print_tree(out)
    return 0


def _print_tree(d: dict, indent: int = 0) -> None:
    for k, v in d.items():
        if isinstance(v, dict):
            print(" " * indent + f"{k}:")
            _print_tree(v, indent + 2)
        else:
            if isinstance(v, float):
                v = f"{v:.6g}"
            elif isinstance(v, (list, tuple)) and v and isinstance(v[0], float):
                v = "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
            print(" " * indent + f"{k}: {v}")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    return str(o)


# ---------------------------------------------------------------------------------------- synth
def cmd_synth(args: argparse.Namespace) -> int:
    from gegs.data.pairs import save_pair
    from gegs.data.synthetic import demo_pair, make_pair

    t0 = time.perf_counter()
    if args.demo:
        pair = demo_pair()
    else:
        overrides = {"overlap": args.overlap, "seed": args.seed}
        pair = make_pair(**overrides)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_pair(out, pair)
    m = pair.meta
    print(f"wrote {out}: {len(pair.src)} / {len(pair.tgt)} points, overlap src {m.get('overlap_src', float('nan')):.3f}"
          f" tgt {m.get('overlap_tgt', float('nan')):.3f} (requested {m.get('overlap_requested', args.overlap)}),"
          f" {time.perf_counter() - t0:.1f} s")
    return 0


# ------------------------------------------------------------------------------------- register
def _progress_observer(enabled: bool):
    """A tqdm bar over the pipeline's stages (stderr), or a no-op."""
    if not enabled:
        return None
    from tqdm import tqdm

    stages = {"PairLoaded": "superpoints", "SuperpointGaussians": "matching", "Correspondences": "estimator",
              "CoarsePose": "refine", "Finished": "done", "Failed": "failed"}
    bar = tqdm(total=6, desc="register", unit="stage", file=sys.stderr, leave=False)

    def obs(ev):
        if ev.type in stages:
            bar.set_postfix_str(stages[ev.type])
            bar.update(1)
        if ev.type in ("Finished", "Failed"):
            bar.close()

    return obs


def cmd_register(args: argparse.Namespace) -> int:
    global _FAST_EXIT
    _FAST_EXIT = True  # entry(): nothing is left to do after it returns
    from gegs.config import resolve
    from gegs.io import read_transform
    from gegs.pipeline import Pipeline

    # only what the user typed overrides --config (the flags default to None: resolve skips them)
    cfg = resolve(json.loads(Path(args.config).read_text()) if args.config else None, {
        "matcher": args.matcher or None, "coarse": args.coarse, "device": args.device,
        "model": {"weights": args.weights or None},
        "gaussian_registration": {"enabled": False if args.no_gaussian else None},
        "estimator": {"free_space": "camera" if args.camera_frame else None},
        "fine": {"enabled": False if args.no_fine else None, "photometric": "on" if args.photo else None,
                 "record_renders": True if args.rrd else None}})
    init = read_transform(args.init) if args.init else None
    if cfg.coarse == "none" and init is None:
        raise GegsError("--coarse none runs only the fine stage and needs a start pose: add --init FILE")

    batch = len(args.inputs) > 2 or (len(args.inputs) == 2 and all(_is_pair_file(Path(p)) for p in args.inputs))
    if batch:
        bad = [p for p in args.inputs if not _is_pair_file(Path(p))]
        if bad:
            raise InputError(bad[0], "several inputs must all be pair .npz files", expected="PAIR.npz ...",
                             got=Path(bad[0]).name)
        for flag, val in (("--gt", args.gt), ("--init", args.init), ("--rrd", args.rrd), ("--json", args.json)):
            if val:
                raise GegsError(f"{flag} takes one registration; with several pairs use --json-dir DIR")
    elif args.json_dir:
        raise GegsError("--json-dir is for several pairs; use --json OUT for one")

    # validates the config and the matcher before any file is read (start-up paid once); one pair: only
    # what every run needs is loaded up front (the renderer's kernels when a run renders: Pipeline)
    pipe = Pipeline(cfg, warm=batch)
    obs = _progress_observer(not args.quiet and sys.stderr.isatty())
    if obs is not None:
        pipe.emit.add(obs)
    if not batch:
        pair = load_inputs(args.inputs, args.gt)
        res = _register_one(pipe, pair, init, args.rrd, args.json)
        return exit_code(res)
    from gegs.data.pairs import load_pair

    worst = 0
    for path in args.inputs:
        pair = load_pair(path)
        print(f"== {pair.name or Path(path).stem}")
        out = Path(args.json_dir) / f"{Path(path).stem}.json" if args.json_dir else None
        res = _register_one(pipe, pair, None, None, out)
        worst = max(worst, exit_code(res))
    return worst


def exit_code(res) -> int:
    """0 registered, 4 uncertain (refined, not trusted), 3 not registered."""
    return 0 if res.success else 4 if res.outcome == "uncertain" else 3


def _register_one(pipe, pair, init, rrd: str | None, json_path) -> object:
    """One registration: warnings, the optional rerun recording, the 4x4 on stdout, status on stderr,
    the JSON file."""
    for c in (pair.src, pair.tgt):
        for w in c.warnings:
            print(f"gegs: warning: {c.name}: {w}", file=sys.stderr)
    recorder = None
    if rrd:
        from gegs.recording import RerunRecorder

        recorder = RerunRecorder(rrd, recording_id=f"{pair.name}-{time.strftime('%Y%m%d-%H%M%S')}")
        pipe.emit.add(recorder)
    try:
        res = pipe.run(pair, init=init)
    finally:
        if recorder is not None:
            recorder.close()

    out = res.to_json()
    out["pair"] = pair.name
    print(_fmt_T(res.transform))
    conf = "" if res.confidence is None else f" (confidence {res.confidence:.2f})"
    print(f"gegs: {res.outcome or ('registered' if res.success else 'not registered')}{conf}: {res.reason} "
          f"({res.timings.get('total', 0):.2f} s)", file=sys.stderr)
    if res.metrics:
        m = res.metrics
        rmse = "n/a" if m.get("rmse_m") is None else f"{m['rmse_m']:.4f} m"
        print(f"gegs: vs ground truth: RRE {m['rre_deg']:.3f} deg, RTE {m['rte_m'] * 100:.2f} cm, RMSE {rmse}, "
              f"within 15 deg / 30 cm: {m['success']}", file=sys.stderr)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(out, indent=2, default=_json_default))
    return res


# ---------------------------------------------------------------------------------------- bench
def cmd_bench(args: argparse.Namespace) -> int:
    import time

    from gegs import bench
    from gegs.bench.runner import executor, print_progress
    from gegs.bench.summary import markdown_tables

    methods = list(bench.METHODS) if args.methods.strip() == "all" else [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in bench.METHODS:
            raise GegsError(f"--methods: unknown method {m!r} (expected some of {', '.join(bench.METHODS)})")
    samples = [int(x) for x in args.samples.split(",") if x.strip()] if args.samples else []
    if any(n < 3 or n > 1_000_000 for n in samples):
        raise GegsError(f"--samples: each count must be 3..1000000, got {args.samples!r}")
    if args.workers < 1 or args.workers > 256:
        raise GegsError(f"--workers: expected 1..256, got {args.workers}")
    config = None
    if args.config:
        try:
            config = json.loads(Path(args.config).read_text())
        except (OSError, ValueError) as e:
            raise GegsError(f"--config {args.config}: not a JSON file ({e})") from None
        from gegs.config import RegistrationConfig

        RegistrationConfig.from_dict(config)  # a bad key or value fails here, before any pair runs
    specs = args.sources or ["shared"]
    refs = bench.resolve(specs, Path(args.data) if args.data else None, per_bin=args.per_bin)
    if args.limit:
        refs = refs[: args.limit]
    out_json = Path(args.json or (Path(args.report) / "results.json" if args.report else "out/bench.json"))
    kind = "ray" if args.ray else args.executor
    print(f"bench: {len(refs)} pairs x {len(methods)} methods ({kind}); results -> {out_json}", file=sys.stderr)
    t0 = time.perf_counter()
    doc = bench.run(refs, methods, json_path=out_json, config=config, samples=samples, specs=specs,
                    execute=executor(kind, args.workers, "" if args.ray in (None, "auto") else args.ray),
                    progress=print_progress())
    wall = time.perf_counter() - t0
    print(markdown_tables(doc["rows"], methods))
    print(f"\nwall time {wall:.0f} s", file=sys.stderr)
    if args.report:
        from gegs.bench.report import write_report

        page = write_report(doc, args.report, app=args.app_url, wall_s=wall)
        print(f"report: {page}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------------------- train
def cmd_train(args: argparse.Namespace) -> int:
    from gegs.config import TrainConfig
    from gegs.errors import ConfigError

    d: dict = {}
    if args.config:
        try:
            d = json.loads(Path(args.config).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ConfigError(f"{args.config}: not a readable JSON config ({e})") from None
    for key, val in (("out", args.out), ("data", args.data), ("max_minutes", args.max_minutes),
                     ("iterations", args.iterations), ("device", args.device), ("init", args.init),
                     ("lora_rank", args.lora)):
        if val is not None:
            d[key] = val
    cfg = TrainConfig.from_dict(d)
    from gegs.train.loop import train

    overrides = {k: v for k, v in (("iterations", args.iterations), ("max_minutes", args.max_minutes)) if v is not None}
    summary = train(cfg, resume=args.resume, progress=not args.quiet and sys.stderr.isatty(),
                    log=lambda m: print(m, file=sys.stderr), resume_overrides=overrides)
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, rank 0 speaks for the run
        print(json.dumps(summary, indent=2, default=_json_default))
    return 0


# ----------------------------------------------------------------------------------------- main
def cmd_warmup(args: argparse.Namespace) -> int:
    """Run one tiny registration through every compiled path (the rasterizer forward and backward, the
    photometric normal equations, the learned matcher) so Numba writes its on-disk cache now: a fresh
    clone's first job otherwise spends minutes compiling (``scripts/setup.sh`` runs this)."""
    from gegs.config import RegistrationConfig
    from gegs.data.synthetic import make_pair
    from gegs.pipeline import Pipeline

    t0 = time.perf_counter()
    pair = make_pair(overlap=0.7, seed=0, width=96, height=72, voxel=0.03)
    Pipeline(RegistrationConfig.from_dict({"fine": {"photometric": "on", "polish": "none"}})).run(pair)
    print(f"gegs: kernels compiled and cached ({time.perf_counter() - t0:.0f} s)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from gegs.bench.methods import DEFAULT_METHODS as BENCH_METHODS  # light: numpy and gegs.types

    p = argparse.ArgumentParser(prog="gegs", description="GeGS-PCR colored point-cloud registration")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("info", help="points, bounds and color stats of a cloud or pair file")
    s.add_argument("file")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("warmup", help="compile the renderer's kernels into their cache (set-up runs this once)")
    s.set_defaults(func=cmd_warmup)

    s = sub.add_parser("synth", help="generate a synthetic colored scan pair (npz)")
    s.add_argument("--overlap", type=float, default=0.5, help="3DMatch-convention overlap, 0.1-0.9")
    s.add_argument("--seed", type=int, default=0, help="seeds >= 9000 are reserved for evaluation")
    s.add_argument("--demo", action="store_true", help="the app's built-in demo pair")
    s.add_argument("--out", required=True, help="output .npz")
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser("register", help="register SRC onto TGT (or a PAIR.npz); prints the 4x4 transform")
    s.add_argument("inputs", nargs="+", metavar="FILE",
                   help="PAIR.npz, or SRC TGT in any readable format, or several PAIR.npz (start-up paid once)")
    s.add_argument("--json", metavar="OUT", help="write transform, timings, iterations, metrics as JSON")
    s.add_argument("--json-dir", metavar="DIR", help="several pairs: write DIR/<pair>.json for each")
    s.add_argument("--gt", metavar="FILE", help="4x4 ground-truth transform (text) for metrics")
    s.add_argument("--matcher", choices=["fpfh", "learned"], default=None,
                   help="superpoint matcher: the learned GeGS-PCR network or the training-free FPFH+color one "
                        "(default: the config's, see gegs.config)")
    s.add_argument("--weights", metavar="CKPT", help="learned matcher: a checkpoint from gegs train (default: the shipped one)")
    s.add_argument("--coarse", choices=["lgr", "ransac", "none"], default=None,
                   help="robust estimator, or 'none' to skip the coarse stage (needs --init)")
    s.add_argument("--no-gaussian", action="store_true", help="ablation: skip Gaussian superpoint registration")
    s.add_argument("--no-fine", action="store_true", help="coarse stage only")
    s.add_argument("--photo", action="store_true", help="always use the photometric term (eq. 10) in the fine stage (default: when geometry is degenerate)")
    s.add_argument("--camera-frame", action="store_true",
                   help="SRC and TGT are depth scans in their cameras' frames (camera at the origin, +z forward): "
                        "the confidence also reads the free space each camera saw (RGB-D pair files say so "
                        "themselves)")
    s.add_argument("--init", metavar="FILE", help="4x4 start pose (text); with --coarse none the fine stage starts there")
    s.add_argument("--config", metavar="JSON", help="config overrides as a JSON file (see gegs.config)")
    s.add_argument("--device", default=None, help="torch device (cpu, cuda, cuda:1, ...; default: the config's, cpu)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--rrd", metavar="OUT", help="write a rerun recording of the run")
    s.set_defaults(func=cmd_register)

    s = sub.add_parser("bench", help="every method on the same pairs: IR, FMR, PIR, RR, RRE, RTE, RMSE, time; report")
    s.add_argument("sources", nargs="*", metavar="SPEC",
                   help="PAIR.npz, a folder of them, shared (default: the real dataset-GT pairs + 7scenes-val), "
                        "7scenes-val, 7scenes, rgbd:FOLDER, synth[:N], 3dmatch:ROOT, 3dlomatch:ROOT, kitti:ROOT[:PAIRS.txt]")
    s.add_argument("--methods", default=",".join(BENCH_METHODS),
                   help="comma-separated: gegs, gegs_fpfh, gegs_coarse, gegs_no_gaussian, gegs_ransac, gegs_photo, "
                        "gegs_no_photo, gegs_no_polish, fpfh_ransac, ransac_cicp, ransac_gicp; or all")
    s.add_argument("--samples", default="", help="RANSAC sample sweep on each method's correspondences (Table 1), "
                                                "e.g. 5000,2500,1000,500,250")
    s.add_argument("--data", help="shared data folder (default: $GEGS_SHARED_DATA or ../shared/data)")
    s.add_argument("--per-bin", type=int, help="RGB-D sources: at most this many pairs per overlap bin (evenly by overlap)")
    s.add_argument("--limit", type=int, help="only the first N pairs")
    s.add_argument("--config", metavar="JSON", help="config overrides for the GeGS methods (a JSON file)")
    s.add_argument("--json", metavar="OUT", help="results (rewritten after every pair; an existing one is resumed)")
    s.add_argument("--report", metavar="DIR", help="write the HTML + markdown + PNG report there")
    s.add_argument("--app-url", default="http://127.0.0.1:8000", help="where the report's debugger links point")
    s.add_argument("--executor", default="process", choices=("process", "serial"), help="local executor")
    s.add_argument("--workers", type=int, default=1, help="worker processes (each runs whole pairs)")
    s.add_argument("--ray", nargs="?", const="auto", default=None, metavar="ADDRESS",
                   help="run one task per pair on Ray (auto: a local instance; or a cluster address)")
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser("train", help="train the learned GeGS-PCR matcher (checkpoints, --resume, CSV + rerun logs)")
    s.add_argument("config", nargs="?", help="TrainConfig overrides as JSON (see gegs.config.TrainConfig)")
    s.add_argument("--out", help="run folder (default runs/train)")
    s.add_argument("--data", help="a 3DMatch/Color3DMatch folder (gt.log + cloud_bin_*) to train on")
    s.add_argument("--resume", action="store_true", help="continue the run in --out where it stopped")
    s.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this many minutes")
    s.add_argument("--iterations", type=int, help="total optimizer steps")
    s.add_argument("--init", help="start from this checkpoint's weights (fine-tuning, LoRA)")
    s.add_argument("--lora", type=int, help="LoRA rank: freeze the network and train adapters only")
    s.add_argument("--device", help="torch device")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_train)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from gegs._malloc import tune_allocator

    tune_allocator()  # freed tensors' memory reused, not page-faulted again (gegs/_malloc.py)
    try:
        return int(args.func(args) or 0)
    except GegsError as e:
        print(f"gegs: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gegs: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug in GeGS: one line, traceback only on request
        if os.environ.get("GEGS_DEBUG"):
            raise
        print(f"gegs: internal error: {type(e).__name__}: {e} (set GEGS_DEBUG=1 for the traceback)",
              file=sys.stderr)
        return 1


_FAST_EXIT = False  # set by a command whose process has nothing left to do at exit (cmd_register)


def entry() -> None:
    """The ``gegs`` console script: :func:`main`, then the exit. After ``register`` the process leaves
    without the interpreter's teardown (``os._exit`` once stdout and stderr are flushed): unloading
    torch, Open3D and their thread pools took ~0.45 s of a one-shot ``gegs register`` on these 2 cores
    (issue #22, ``benchmarks/startup.py``), and by then every file it writes is written and closed
    (the JSON, the rerun recording: ``_register_one``). Other commands exit normally."""
    code = main()
    if _FAST_EXIT:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # a closed pipe: nothing more can be said there
                pass
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":  # python -m gegs.cli
    entry()
