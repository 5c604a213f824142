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
