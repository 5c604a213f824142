"""Shared fixtures.

``shared_data`` is the real-data folder (``$GEGS_SHARED_DATA`` or ``../shared/data``). Tests that need
it skip with a reason when it is absent, except under CI (``CI=true``), where it is always present and
its absence is a failure.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gegs.data import shared_data_dir


@pytest.fixture(scope="session")
def shared_data() -> Path:
    p = shared_data_dir()
    if p is None:
        msg = "shared data not found: set GEGS_SHARED_DATA or place it at ../shared/data beside the repo"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg + " (CI=true: it must be present in CI)")
        pytest.skip(msg)
    return p


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def running_app(home: Path, env: dict | None = None, args: tuple[str, ...] = ()):
    """``gegs-app`` (uvicorn) in a subprocess on a free loopback port; yields its base URL."""
    with running_app_process(home, env, args) as (base, _proc):
        yield base


@contextlib.contextmanager
def running_app_process(home: Path, env: dict | None = None, args: tuple[str, ...] = ()):
    """``gegs-app`` (uvicorn) in a subprocess on a free loopback port; yields (base URL, Popen).

    A port picked free can be taken before the server binds it (by another server's viser or rerun
    ports, which the OS also picks): then the server exits at once, and this tries another port."""
    import tempfile

    import httpx

    log = tempfile.TemporaryFile()  # not a pipe: a busy server's access log would fill it and block the server
    for _attempt in range(4):
        port = free_port()
        log.seek(0)
        log.truncate()
        proc = subprocess.Popen([sys.executable, "-c", "from app.main import main; main()", "--port", str(port),
                                 "--home", str(home), *args], stdout=log, stderr=subprocess.STDOUT,
                                env=dict(os.environ, **(env or {})))
        base = f"http://127.0.0.1:{port}"
        deadline = time.time() + 60
        up = False
        while time.time() < deadline and proc.poll() is None:
            try:
                if httpx.get(base + "/api/health", timeout=1).status_code == 200:
                    up = True
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        if up:
            break
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        log.seek(0)
        out = log.read().decode(errors="replace")
        if "already in use" not in out:
            pytest.fail("server did not come up: " + out[-2000:])
    else:
        pytest.fail("server did not come up: no free port after 4 tries")
    proc.log = log  # the server's output so far: proc.log.seek(0); proc.log.read()
    try:
        yield base, proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(10)
        log.close()


_POLLER = """
import json, os, sys, time
import httpx
base, stop = sys.argv[1], sys.argv[2]
times = []
with httpx.Client(timeout=30) as c:
    t_end = time.time() + 120
    while time.time() < t_end and (not os.path.exists(stop) or len(times) < 2):
        t0 = time.perf_counter()
        assert c.get(base + "/api/health").status_code == 200
        times.append(time.perf_counter() - t0)
        print(len(times), flush=True)
        time.sleep(0.05)
print(json.dumps(times), flush=True)
"""


class Health:
    """Polls /api/health from another process while a test does something hostile (a thread here would
    measure this process's own GIL contention: the 50-stream test reads 50 streams in threads).
    ``times`` are the answer times (s), ``worst`` the slowest; at least one answer before and after."""

    def __init__(self, base: str) -> None:
        import tempfile

        self.base, self.times = base, []
        self._stop = Path(tempfile.mkdtemp()) / "stop"
        self._cmd = [sys.executable, "-c", _POLLER, base, str(self._stop)]

    def __enter__(self) -> Health:
        self._p = subprocess.Popen(self._cmd, stdout=subprocess.PIPE, text=True)
        self._p.stdout.readline()  # the first answer came back
        return self

    def __exit__(self, *exc) -> None:
        self._stop.write_text("")
        out, _ = self._p.communicate(timeout=60)
        self.times = json.loads(out.strip().splitlines()[-1])

    @property
    def worst(self) -> float:
        return max(self.times) if self.times else float("inf")


@pytest.fixture(scope="module")
def quiet_app(tmp_path_factory):
    """A ``gegs-app`` on a fresh home without the live rerun viewer, shared by one test module:
    yields (base URL, home)."""
    home = tmp_path_factory.mktemp("home")
    with running_app(home, env={"GEGS_RERUN_VIEWER": "0"}) as base:
        yield base, home


def assert_responsive(h: Health) -> None:
    """The server kept answering /api/health while the test did something hostile. A blocked event loop
    shows as seconds-long answers (a 25M-point inflate, a 3 MB body parsed on the loop: 1.5-6 s before the
    fixes); typical answers take milliseconds. The bounds leave room for a loaded 2-core CI machine, where
    single answers reached 0.55 s with nothing blocked (a fixed 0.5 s bound failed there)."""
    import numpy as np

    assert h.times, "no health answer came back"
    assert float(np.median(h.times)) < 0.25 and h.worst < 2.0, (sorted(h.times)[-5:], len(h.times))


def wait_done(base: str, job_id: str, timeout: float = 120) -> dict:
    """Poll ``GET /api/jobs/{id}`` until the job is final; returns it (fails the test on timeout)."""
    import httpx

    deadline = time.time() + timeout
    while time.time() < deadline:
        job = httpx.get(f"{base}/api/jobs/{job_id}").json()
        if job["status"] in ("done", "failed", "cancelled"):
            return job
        time.sleep(0.2)
    pytest.fail(f"job {job_id} did not finish in {timeout:g} s")


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """One line saying why the real-data tests skipped (``-q`` shows no skip reasons)."""
    skipped = terminalreporter.stats.get("skipped", [])
    n = sum(1 for r in skipped if "shared data not found" in str(getattr(r, "longrepr", "")))
    if n:
        terminalreporter.write_line(f"{n} tests skipped: the shared data was not found; set GEGS_SHARED_DATA "
                                    "or place it at ../shared/data beside the repository to run them")
