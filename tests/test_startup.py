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
