"""The app server over real HTTP: uvicorn on a free port, httpx as the client."""

import httpx
import pytest
from conftest import running_app


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("home")) as base:
        yield base


def test_health_and_page(server):
    r = httpx.get(server + "/api/health")
    assert r.status_code == 200 and r.json()["status"] == "ok"
    page = httpx.get(server + "/")
    assert page.status_code == 200 and "GeGS" in page.text
    assert httpx.get(server + "/docs").status_code == 200
    assert httpx.get(server + "/api/nope").status_code == 404
    for asset in ("/static/app.js", "/static/app.css"):
        assert httpx.get(server + asset).status_code == 200


def test_demo_flag_and_busy_port(tmp_path):
    """`gegs-app --demo` (what `make demo` runs) builds its pipeline, then announces the page of a demo job
    that then finishes without start-up of its own;
    a second app on the same port exits 2 with one line saying so (no traceback)."""
    import os
    import re
    import subprocess
    import sys
    import time

    from conftest import free_port

    port = free_port()
    cmd = [sys.executable, "-c", "import sys; from app.main import main; sys.exit(main())", "--port", str(port), "--home",
           str(tmp_path / "h"), "--demo", "--no-rerun-viewer"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        lines = [proc.stdout.readline() for _ in range(2)]
        assert lines[0].strip() == f"GeGS debugger ready: http://127.0.0.1:{port}/", lines
        m = re.search(r"\?job=([0-9a-f]+)", lines[1])
        assert m, lines
        deadline = time.time() + 120
        while time.time() < deadline:
            job = httpx.get(f"http://127.0.0.1:{port}/api/jobs/{m.group(1)}").json()
            if job["status"] not in ("queued", "running"):
                break
            time.sleep(0.3)
        assert job["status"] == "done" and job["pair_id"] == "demo", job
        # the server built its pipeline before "ready" (issue #22): the demo job paid no start-up
        health = httpx.get(f"http://127.0.0.1:{port}/api/health").json()
        assert health["startup"]["pipeline"] == "ready" and health["startup"]["seconds"] > 0, health
        assert job["result"]["timings"]["startup"] < 0.5, job["result"]["timings"]
        busy = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert busy.returncode == 2 and "already in use" in busy.stderr and "Traceback" not in busy.stderr
    finally:
        proc.terminate()
        proc.wait(10)


def _descendants(pid: int) -> set[int]:
    """Live (non-zombie) processes below ``pid``, read from /proc."""
    import os
    from pathlib import Path

    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                f = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if f[0] != "Z":
                parent[int(d)] = int(f[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier} - out
        out |= frontier
    return out


def _alive(pid: int) -> bool:
    from pathlib import Path

    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_sigterm_stops_the_rerun_viewer_and_every_child(tmp_path):
    """Stopping gegs-app must not leave the rerun viewer behind: its launcher runs the real binary as a
    child, which survived the launcher's terminate (issue #12) and kept its ports and memory."""
    import subprocess
    import sys
    import time

    from conftest import free_port

    port = free_port()
    proc = subprocess.Popen([sys.executable, "-c", "from app.main import main; main()", "--port", str(port),
                             "--home", str(tmp_path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        assert httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=5).status_code == 200
        viewer = httpx.get(f"http://127.0.0.1:{port}/api/viewer", timeout=5)
        kids = _descendants(proc.pid)
        if viewer.status_code == 200 and viewer.json().get("rerun"):
            assert kids, "the live viewer runs but no child process was found"
    finally:
        proc.terminate()
        proc.wait(20)
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.1)
    assert not [k for k in kids if _alive(k)], "child processes left after SIGTERM"


def test_a_rerun_port_held_by_another_process_is_not_reported_as_a_running_viewer():
    """An orphaned viewer (or anything) listening on the configured port: before, the start-up check
    connected to *it* and reported the live viewer running; now the start is refused, naming the port."""
    import socket

    from app.rerun_viewer import RerunViewer, rerun_binary

    if rerun_binary() is None:
        pytest.skip("the rerun CLI is not installed")
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        port = squatter.getsockname()[1]
        v = RerunViewer("127.0.0.1", grpc_port=0, web_port=port)
        try:
            assert not v.start(timeout=5)
            assert not v.running and f"port {port} is already in use" in v.error, v.error
        finally:
            v.stop()
