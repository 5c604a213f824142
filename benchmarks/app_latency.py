"""The debugger end to end over HTTP: latency to the first viser event, streamed steps, concurrency.

Starts ``gegs-app`` (uvicorn, its own process) on a free port with a fresh ``GEGS_HOME``, then:

1. one job on each pair: time from the job's start (``job.started``, set by the worker) to the first
   event applied in its viser scene (``scene.first_event_at``), the same for the SSE stream's first
   event as seen by a client connected before the job starts; the number of RefineStep events
   streamed vs the result's iterations;
2. two jobs of the first pair submitted together (2 workers): both must finish; their wall times
   against the single job's (the ratio is what running two at once costs on this machine).

Usage: ``python benchmarks/app_latency.py [PAIR.npz ...]`` (default: the built-in demo pair, and the
ICL-NUIM pair of the shared data when present: 58k/59k points). Prints a table.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent


def start_app(home: Path) -> tuple[subprocess.Popen, str]:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-c", "from app.main import main; main()", "--port", str(port),
                             "--home", str(home)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            if httpx.get(base + "/api/health", timeout=1).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit("the app did not start")


def upload(base: str, path: Path) -> str:
    with open(path, "rb") as f:
        r = httpx.post(base + "/api/pairs", files={"pair": (path.name, f.read())}, timeout=120)
    r.raise_for_status()
    return r.json()["id"]


def wait(base: str, job_id: str, timeout: float = 600) -> dict:
    deadline = time.time() + timeout
    while time.time() < deadline:
        j = httpx.get(f"{base}/api/jobs/{job_id}").json()
        if j["status"] in ("done", "failed", "cancelled"):
            return j
        time.sleep(0.1)
    raise SystemExit(f"job {job_id} did not finish")


def sse_first(base: str, job_id: str, out: dict) -> None:
    """Follow a job's SSE stream; record the arrival time of the first event and count RefineSteps."""
    n_steps = 0
    with httpx.stream("GET", f"{base}/api/jobs/{job_id}/events", timeout=600) as r:
        for line in r.iter_lines():
            if line.startswith("event:"):
                out.setdefault("first", time.time())
                kind = line.split(":", 1)[1].strip()
                n_steps += kind == "RefineStep"
                if kind in ("Finished", "Failed"):
                    break
    out["refine_steps"] = n_steps


def one_job(base: str, pair_id: str) -> dict:
    j = httpx.post(base + "/api/jobs", json={"pair_id": pair_id}, timeout=120).json()
    sse: dict = {}
    t = threading.Thread(target=sse_first, args=(base, j["id"], sse))
    t.start()
    job = wait(base, j["id"])
    t.join(60)
    scene = httpx.get(f"{base}/api/jobs/{j['id']}/scene", timeout=120).json()
    return {"job": job, "scene": scene, "sse": sse}


def main(argv: list[str]) -> None:
    pairs = [Path(a) for a in argv]
    if not pairs:
        shared = Path(os.environ.get("GEGS_SHARED_DATA", ROOT.parent / "shared" / "data"))
        icl = shared / "pairs" / "icl_lr1_f0000_f0004_clean.npz"
        pairs = [Path("demo")] + ([icl] if icl.is_file() else [])
    home = Path(tempfile.mkdtemp(prefix="gegs-bench-home-"))
    proc, base = start_app(home)
    try:
        ids = {str(p): ("demo" if str(p) == "demo" else upload(base, p)) for p in pairs}
        info = {p["id"]: p for p in httpx.get(base + "/api/pairs", timeout=120).json()}
        print("| pair | points src/tgt | job wall s | first viser event s | first SSE event s | RefineSteps streamed / iterations |")
        print("|---|---|---|---|---|---|")
        singles = {}
        for name, pid in ids.items():
            r = one_job(base, pid)
            job, sc, sse = r["job"], r["scene"], r["sse"]
            assert job["status"] == "done", job
            wall = job["finished"] - job["started"]
            singles[pid] = wall
            lat_v = sc["first_event_at"] - job["started"]
            lat_s = sse.get("first", float("nan")) - job["started"]
            n_it = len(job["result"]["iterations"])
            p = info[pid]
            print(f"| {Path(name).stem} | {p['n_src']}/{p['n_tgt']} | {wall:.2f} | {lat_v:.3f} | {lat_s:.3f} | "
                  f"{sse.get('refine_steps')} / {n_it} |")
        pid = next(iter(ids.values()))
        t0 = time.time()
        jobs = [httpx.post(base + "/api/jobs", json={"pair_id": pid}, timeout=120).json()["id"] for _ in range(2)]
        done = [wait(base, j) for j in jobs]
        total = time.time() - t0
        walls = [d["finished"] - d["started"] for d in done]
        print()
        print(f"two concurrent jobs on {pid}: statuses {[d['status'] for d in done]}, wall {walls[0]:.2f} s and "
              f"{walls[1]:.2f} s (single: {singles[pid]:.2f} s, ratio {max(walls) / singles[pid]:.2f}); "
              f"both done after {total:.2f} s")
        print(json.dumps({"home": str(home)}))
    finally:
        proc.terminate()
        proc.wait(10)


if __name__ == "__main__":
    main(sys.argv[1:])
