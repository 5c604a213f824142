"""The app server over real HTTP: uvicorn on a free port, httpx as the client."""

import socket
import subprocess
import sys
import time

import httpx
import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    port = free_port()
    home = tmp_path_factory.mktemp("home")
    proc = subprocess.Popen([sys.executable, "-c", "from app.main import main; main()", "--port", str(port),
                             "--home", str(home)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            if httpx.get(base + "/api/health", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.2)
    else:
        proc.kill()
        pytest.fail("server did not come up: " + proc.stdout.read().decode(errors="replace")[-2000:])
    yield base
    proc.terminate()
    proc.wait(10)


def test_health_and_page(server):
    r = httpx.get(server + "/api/health")
    assert r.status_code == 200 and r.json()["status"] == "ok"
    page = httpx.get(server + "/")
    assert page.status_code == 200 and "GeGS" in page.text
    assert httpx.get(server + "/docs").status_code == 200
    assert httpx.get(server + "/api/nope").status_code == 404
