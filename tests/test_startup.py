"""Issue #14: stage timings measure the algorithm; start-up is reported apart; several pairs per call."""

from __future__ import annotations

import json
import subprocess
import sys

SCRIPT = r"""
import json, sys
from gegs.data.synthetic import make_pair
pair = make_pair(overlap=0.6, seed=5, width=120, height=90, voxel=0.03)
before = {m: m in sys.modules for m in ("open3d", "gegs.render.rasterize", "gegs.registration.fine")}
from gegs.pipeline import Pipeline
seen = []
def obs(ev):  # the first event of a run: what is already imported when the timed stages begin
    if type(ev).__name__ == "PairLoaded":
        seen.append({m: m in sys.modules for m in ("open3d", "gegs.render.rasterize", "gegs.registration.fine")})
pipe = Pipeline(observers=[obs])
r1, r2 = pipe.run(pair), pipe.run(pair)
print(json.dumps({"before": before, "seen": seen, "t1": r1.timings, "t2": r2.timings,
                  "plotly": any(m.split(".")[0] in ("dash", "plotly") for m in sys.modules)}))
"""


def test_first_run_stage_timings_exclude_imports():
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout.strip().splitlines()[-1])
    # the synthetic generator itself uses Open3D's ray caster, so only the renderer is new here
    assert not d["before"]["gegs.render.rasterize"]
    assert all(d["seen"][0].values()), d["seen"]  # imported before the first timed stage began
    assert d["t1"]["startup"] > 0 and d["t2"]["startup"] == 0
    assert d["t1"]["total"] < d["t1"]["total"] + d["t1"]["startup"]
    for stage in ("superpoints", "matching", "estimator", "fine"):
        assert stage in d["t1"] and stage in d["t2"]
    assert not d["plotly"], "Open3D's dash/plotly stack was imported (gegs/_open3d.py defers it)"


def test_register_several_pairs_in_one_call(tmp_path):
    from gegs.data.pairs import save_pair
    from gegs.data.synthetic import make_pair

    paths = []
    for k, ov in enumerate((0.6, 0.5)):
        p = tmp_path / f"p{k}.npz"
        save_pair(p, make_pair(overlap=ov, seed=10 + k, width=120, height=90, voxel=0.03))
        paths.append(str(p))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "gegs.cli", "register", *paths, "--json-dir", str(out), "--no-fine",
                        "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode in (0, 3), r.stderr
    assert r.stdout.count("== ") == 2
    for k in range(2):
        res = json.loads((out / f"p{k}.json").read_text())
        assert len(res["transform"]) == 4 and "rre_deg" in res["metrics"]
    # mixing a pair with a cloud is a clear error, before any work
    r = subprocess.run([sys.executable, "-m", "gegs.cli", "register", paths[0], paths[1], str(tmp_path / "x.ply"),
                        "--json-dir", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "pair .npz" in r.stderr and "Traceback" not in r.stderr


LAZY = r"""
import json, sys
from gegs.data.synthetic import make_pair
from gegs.pipeline import Pipeline
pair = make_pair(overlap=0.6, seed=5, width=120, height=90, voxel=0.03)
pipe = Pipeline(warm=False)  # what a one-shot `gegs register PAIR` builds
r = pipe.run(pair)
out = {"photometric": r.details["fine"]["photometric"], "numba": "numba" in sys.modules}
from gegs.config import RegistrationConfig
sure = Pipeline(RegistrationConfig.from_dict({"fine": {"photometric": "on"}}), warm=False)  # sure to render: its kernels load up front
out["numba_after_photometric_on"] = "numba" in sys.modules
r2 = sure.run(pair)
out["photo_ran"] = any(it.n_pix > 0 for it in r2.iterations)
print(json.dumps(out))
"""


def test_a_one_shot_pipeline_loads_the_renderer_only_when_a_run_can_render():
    """Issue #22: ``Pipeline(warm=False)`` (the CLI's single pair) does not import Numba for a fine stage
    that never renders; a config that always renders loads it when built, and renders."""
    r = subprocess.run([sys.executable, "-c", LAZY], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["photometric"] is False  # 'auto' on a room: geometry is not degenerate, nothing renders
    assert d["numba"] is False, "the fine stage imported Numba although nothing rendered"
    assert d["numba_after_photometric_on"] is True and d["photo_ran"] is True


def test_register_exits_fast_with_everything_written_and_its_status(tmp_path):
    """The console entry leaves with ``os._exit`` after ``register``: stdout (piped, so block-buffered)
    must still carry the whole 4x4, the JSON must be on disk and the exit status must be the verdict's."""
    from gegs.data.pairs import save_pair
    from gegs.data.synthetic import make_pair

    p = tmp_path / "p.npz"
    save_pair(p, make_pair(overlap=0.6, seed=5, width=120, height=90, voxel=0.03))
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "gegs.cli", "register", str(p), "--json", str(out), "--no-fine"],
                       capture_output=True, text=True, timeout=300)
    rows = [line.split() for line in r.stdout.strip().splitlines()]
    assert len(rows) == 4 and all(len(row) == 4 for row in rows), r.stdout
    res = json.loads(out.read_text())
    assert r.returncode == (0 if res["success"] else 4 if res.get("outcome") == "uncertain" else 3)
    assert "gegs: " in r.stderr and "Traceback" not in r.stderr
    # an error still exits 2 with its one line (the fast exit flushes stderr too)
    r = subprocess.run([sys.executable, "-m", "gegs.cli", "register", str(tmp_path / "missing.npz")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("gegs: error:"), r.stderr


def test_the_allocator_tuning_is_set_once_and_can_be_turned_off():
    code = "from gegs._malloc import tune_allocator; print(tune_allocator(), tune_allocator())"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.split() == ["True", "True"], (r.stdout, r.stderr)
    import os

    env = {**os.environ, "GEGS_MALLOC": "default"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0 and r.stdout.split() == ["False", "False"], (r.stdout, r.stderr)
