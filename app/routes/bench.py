"""Benchmark runs in the debugger (``gegs-app --bench DIR``): from "RR dropped" to the failure's scene.

- ``GET /bench``: every run given with ``--bench`` (a ``gegs bench --report`` folder or a results
  JSON): its summary table, its failed and worst-decile pairs, each with an "open" link.
- ``GET /bench/{run}/report``: the run's own report page (its debugger links made relative to this
  server, whatever ``--app-url`` the report was written with).
- ``GET /bench/open?run=&pair=&method=``: a page that posts the request below (a GET must not create
  a job: a cross-site ``<img>`` could; the page's own POST carries this server's Origin).
- ``POST /bench/open``: loads the pair from the run's recipe (``gegs.bench.sources.load``), saves it
  as an uploaded pair named by its id in the run, submits a job with the exact config that method ran
  with in the benchmark (a baseline has none: the job runs GeGS's defaults on the pair the baseline
  failed), and redirects to the job's page.

Only runs named at start-up are read (the server opens no path a client names); run, pair and method
must be ones the run's JSON lists.
"""

from __future__ import annotations

import html
import re
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Form, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse

from gegs.errors import ConfigError, GegsError

router = APIRouter()


class BenchRuns:
    """The runs given at start-up, by name (the folder's name, or the JSON file's stem)."""

    def __init__(self, paths: list[Path] | tuple = ()) -> None:
        self.runs: dict[str, tuple[Path, Path | None]] = {}
        for p in paths:
            p = Path(p).expanduser().resolve()
            js = p / "results.json" if p.is_dir() else p
            if not js.is_file():
                raise GegsError(f"--bench {p}: no results.json there (run `gegs bench ... --report {p}`)")
            name = p.name if p.is_dir() else p.stem
            self.runs[name] = (js, p / "index.html" if p.is_dir() and (p / "index.html").is_file() else None)

    def doc(self, run: str) -> dict[str, Any]:
        from gegs.bench.runner import load_results

        if run not in self.runs:
            raise HTTPException(404, f"unknown benchmark run {run!r} (this server lists {sorted(self.runs)})")
        return load_results(self.runs[run][0])


def _runs(request: Request) -> BenchRuns:
    return request.app.state.bench


def _page(title: str, body: str) -> str:
    return (f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            "<link rel='stylesheet' href='/static/app.css'><style>body{padding:16px;overflow:auto}"
            "table{border-collapse:collapse;margin:6px 0 16px}td,th{border:1px solid #ccc;padding:2px 6px}"
            "</style></head><body>" + body + "</body></html>")


@router.get("/bench", response_class=HTMLResponse)
def bench_index(request: Request) -> str:
    from gegs.bench.report import _table_html, failures
    from gegs.bench.summary import markdown_tables

    runs = _runs(request)
    parts = ["<h1>Benchmark runs</h1>", "<p><a href='/'>back to the debugger</a></p>"]
    if not runs.runs:
        parts.append("<p>No runs: start the server with <code>gegs-app --bench DIR</code> "
                     "(DIR from <code>gegs bench ... --report DIR</code>).</p>")
    for name in runs.runs:
        doc = runs.doc(name)
        meta = doc["meta"]
        parts.append(f"<section class='bench-run' data-run='{html.escape(name)}'><h2>{html.escape(name)}</h2>"
                     f"<p>{len(doc['pairs'])} pairs; methods {html.escape(', '.join(meta['methods']))}; updated "
                     f"{html.escape(str(meta.get('updated', '')))}"
                     + (f" — <a href='/bench/{html.escape(name)}/report'>full report</a>" if runs.runs[name][1] else "")
                     + "</p>")
        parts.append(_table_html(markdown_tables([r for r in doc["rows"] if "@ransac" not in r["method"]],
                                                 meta["methods"])))
        rows = "".join(
            f"<tr><td>{html.escape(f['method'])}</td><td>{html.escape(f['pair'])}</td><td>{html.escape(f['why'])}</td>"
            f"<td><a class='open' href='{html.escape(_open_href(name, f['pair'], f['method']))}'>open</a></td></tr>"
            for f in failures(doc["rows"]))
        parts.append("<h3>Failures and worst 10%</h3><table class='failures'><tr><th>method</th><th>pair</th>"
                     f"<th>why</th><th></th></tr>{rows}</table></section>")
    return _page("GeGS benchmark runs", "".join(parts))


def _open_href(run: str, pair: str, method: str) -> str:
    from urllib.parse import urlencode

    return "/bench/open?" + urlencode({"run": run, "pair": pair, "method": method})


@router.get("/bench/{run}/report", response_class=HTMLResponse)
def bench_report(run: str, request: Request) -> str:
    runs = _runs(request)
    runs.doc(run)  # 404 for an unknown run
    page = runs.runs[run][1]
    if page is None:
        raise HTTPException(404, f"run {run!r} has no report page (it was given as a JSON file)")
    return re.sub(r"href='https?://[^'/]+(/bench/open\?)", r"href='\1", page.read_text())


@router.get("/bench/open", response_class=HTMLResponse)
def bench_open_page(run: str, pair: str, method: str, request: Request) -> str:
    _check(_runs(request).doc(run), pair, method)
    e = html.escape
    return _page("Opening a benchmark pair", f"""<h1>Opening {e(pair)} ({e(method)})</h1>
<form id="open" method="post" action="/bench/open"><input type="hidden" name="run" value="{e(run)}">
<input type="hidden" name="pair" value="{e(pair)}"><input type="hidden" name="method" value="{e(method)}">
<button type="submit">open it as a job</button></form>
<script>document.getElementById("open").submit();</script>""")


def _check(doc: dict[str, Any], pair: str, method: str) -> dict[str, Any]:
    refs = {p["id"]: p for p in doc["pairs"]}
    if pair not in refs:
        raise HTTPException(404, f"pair {pair!r} is not in this run")
    if method not in doc["meta"]["methods"]:
        raise HTTPException(404, f"method {method!r} is not in this run (it ran {doc['meta']['methods']})")
    return refs[pair]


@router.post("/bench/open")
async def bench_open(request: Request, run: str = Form(..., max_length=200), pair: str = Form(..., max_length=500),
                     method: str = Form(..., max_length=100)):
    from app.routes.jobs import with_app_defaults
    from gegs.bench.sources import PairRef, load

    doc = _runs(request).doc(run)
    ref = PairRef.from_dict(_check(doc, pair, method))
    config = doc["meta"].get("method_configs", {}).get(method)
    # the pair's name is the run's pair id alone: one pair opened for two methods is one upload (the
    # store keys uploads by content and keeps the first name), and the job's config says the method
    label = pair
    try:
        p = await run_in_threadpool(load, ref)
    except (GegsError, OSError) as e:
        raise HTTPException(422, f"could not load {pair}: {e}") from None
    pair_id, _ = await run_in_threadpool(request.app.state.pairs.add_upload, p, label)
    try:
        job = request.app.state.manager.submit(pair_id, with_app_defaults(config or {}))
    except ConfigError as e:
        raise HTTPException(422, f"the run's config for {method}: {e}") from None
    return RedirectResponse(f"/?job={job.id}", status_code=303)
