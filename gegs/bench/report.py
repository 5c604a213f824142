"""The benchmark report (``gegs bench ... --report DIR``): offline HTML, markdown tables, PNG plots.

``DIR/index.html`` is self-contained (styles inline, plots embedded as data URIs: it opens from disk,
mailed or archived); ``DIR/tables.md`` has the same tables for a paper draft or an issue; both end
with one row per pair and method (errors, IR, PIR, seconds);
``DIR/plots/*.png`` the plots (RR vs overlap, cumulative RRE and RTE, seconds per stage per method);
``DIR/results.json`` a copy of the run (what ``gegs-app --bench DIR`` lists).

Every failed pair, and the worst tenth of each method's pairs by RTE, links to the debugger:
``{app}/bench/open?run=DIR-name&pair=ID&method=M`` opens that pair as a job with the exact config the
benchmark ran (``gegs-app --bench DIR`` must be running; ``app`` defaults to http://127.0.0.1:8000).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

import numpy as np

from gegs.bench.summary import markdown_tables, rr_by_overlap, summarize

DEFAULT_APP = "http://127.0.0.1:8000"


def _plots(rows: list[dict], methods: list[str]) -> dict[str, bytes]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = [r for r in rows if "@ransac" not in r["method"] and not r.get("error")]
    out: dict[str, bytes] = {}

    def save(fig, name):
        buf = io.BytesIO()
        fig.tight_layout()
        fig.savefig(buf, format="png", dpi=110)
        plt.close(fig)
        out[name] = buf.getvalue()

    ov = rr_by_overlap(base, methods)
    if ov:
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        for m in methods:
            d = [x for x in ov if x["method"] == m]
            if d:
                ax.plot([100 * (x["overlap_lo"] + x["overlap_hi"]) / 2 for x in d], [100 * x["rr_rre_rte"] for x in d],
                        marker="o", label=m)
        ax.set_xlabel("overlap (%)")
        ax.set_ylabel("RR, RRE<15° & RTE<30cm (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        save(fig, "rr_vs_overlap.png")
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for m in methods:
        sel = [r for r in base if r["method"] == m]
        if not sel:
            continue
        for ax, key, scale in ((axes[0], "rre_deg", 1.0), (axes[1], "rte_m", 100.0)):
            v = np.sort([scale * r[key] for r in sel])
            ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", label=m)
    axes[0].set_xscale("log")
    axes[1].set_xscale("log")
    axes[0].set_xlabel("RRE (deg)")
    axes[1].set_xlabel("RTE (cm)")
    for ax in axes:
        ax.set_ylabel("fraction of pairs")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    save(fig, "error_cdf.png")
    # one row a method: the "all" group, or the only group there is
    summ = [s for s in summarize(base, methods) if s["group"] == "all"] or summarize(base, methods)
    if summ:
        fig, ax = plt.subplots(figsize=(6.4, 0.5 + 0.4 * len(summ)))
        left = np.zeros(len(summ))
        for k in ("model", "pose", "fine"):
            v = np.array([s[f"s_{k}"] or 0.0 for s in summ])
            ax.barh([s["method"] for s in summ], v, left=left, label=k)
            left += v
        ax.set_xlabel("seconds per pair (mean)")
        ax.legend(fontsize=7)
        ax.invert_yaxis()
        save(fig, "time_per_stage.png")
    return out


def open_link(app: str, run: str, pair: str, method: str) -> str:
    """The debugger link of one pair and method (``gegs-app --bench`` serves ``/bench/open``)."""
    return f"{app.rstrip('/')}/bench/open?" + urlencode({"run": run, "pair": pair, "method": method})


def failures(rows: list[dict]) -> list[dict]:
    """Per method: failed pairs (RR 15/30 or an error) and the worst tenth by RTE, worst first."""
    out = []
    for m in dict.fromkeys(r["method"] for r in rows if "@ransac" not in r["method"]):
        sel = [r for r in rows if r["method"] == m]
        ok = sorted((r for r in sel if not r.get("error")), key=lambda r: -r["rte_m"])
        worst = {r["pair"] for r in ok[:max(1, math.ceil(0.1 * len(ok)))]} if ok else set()
        for r in [r for r in sel if r.get("error")] + ok:
            why = ("error: " + r["error"]) if r.get("error") else ("failed" if not r.get("success") else
                                                                    "worst 10%" if r["pair"] in worst else "")
            if why:
                out.append({**r, "why": why})
    return out


def _table_html(md: str) -> str:
    """Our own markdown tables (pipes, one header row) as HTML tables; other lines as paragraphs."""
    out, rows = [], []

    def flush():
        if rows:
            head, body = rows[0], rows[2:]
            out.append("<table><thead><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + "</tr></thead><tbody>"
                       + "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
                       + "</tbody></table>")
            rows.clear()

    for line in md.splitlines():
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        else:
            flush()
            if line.strip():
                out.append(f"<p>{html.escape(line)}</p>")
    flush()
    return "\n".join(out)


def write_report(doc: dict[str, Any], out_dir: str | Path, app: str = DEFAULT_APP, wall_s: float | None = None) -> Path:
    """Write the report of a result document; returns ``DIR/index.html``."""
    out = Path(out_dir)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    rows, meta = doc["rows"], doc["meta"]
    methods = [m for m in meta["methods"]]
    md = markdown_tables(rows, methods)
    run = out.resolve().name
    fails = failures(rows)
    head = (f"# GeGS benchmark: {len(doc['pairs'])} pairs, methods {', '.join(methods)}\n\n"
            f"Sources: {', '.join(meta.get('specs') or []) or '-'}; updated {meta.get('updated', '')}"
            + (f"; wall time {wall_s:.0f} s" if wall_s else "") + "\n\n")
    fail_md = ["", "## Failures and worst 10% (open in the debugger: `gegs-app --bench DIR`)", "",
               "| method | pair | why | RRE ° | RTE cm | debugger |", "|---|---|---|---|---|---|"]
    for f in fails:
        link = open_link(app, run, f["pair"], f["method"])
        fail_md.append(f"| {f['method']} | {f['pair']} | {f['why']} | {_n(f.get('rre_deg'))} | "
                       f"{_n(f.get('rte_m'), 100)} | [open]({link}) |")
    per_md = ["", "## Every pair", "", "| pair | method | overlap | RRE ° | RTE cm | RMSE cm | IR | PIR | RR 15°/30cm | s total | error |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "@ransac" in r["method"]:
            continue
        per_md.append(f"| {r['pair']} | {r['method']} | {_n(r.get('overlap'), 100)} | {_n(r.get('rre_deg'))} | "
                      f"{_n(r.get('rte_m'), 100)} | {_n(r.get('rmse_m'), 100)} | {_n(r.get('ir'), 100)} | "
                      f"{_n(r.get('pir'), 100)} | {'yes' if r.get('success') else 'no'} | "
                      f"{_n((r.get('seconds') or {}).get('total'))} | {r.get('error') or ''} |")
    (out / "tables.md").write_text(head + md + "\n" + "\n".join(fail_md) + "\n" + "\n".join(per_md) + "\n")
    plots = _plots(rows, methods)
    for name, png in plots.items():
        (out / "plots" / name).write_bytes(png)
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    imgs = "".join(f'<figure><img alt="{html.escape(n)}" src="data:image/png;base64,{base64.b64encode(b).decode()}">'
                   f"<figcaption>{html.escape(n)}</figcaption></figure>" for n, b in plots.items())
    frows = "".join(
        f"<tr class='fail'><td>{html.escape(f['method'])}</td><td>{html.escape(f['pair'])}</td><td>{html.escape(f['why'])}</td>"
        f"<td>{_n(f.get('rre_deg'))}</td><td>{_n(f.get('rte_m'), 100)}</td>"
        f"<td><a class='open' href='{html.escape(open_link(app, run, f['pair'], f['method']))}'>open in debugger</a></td></tr>"
        for f in fails)
    page = f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><title>GeGS benchmark {html.escape(run)}</title>
<style>body{{font:14px system-ui,sans-serif;margin:24px;max-width:1200px}}table{{border-collapse:collapse;margin:8px 0 20px}}
td,th{{border:1px solid #ccc;padding:3px 7px;text-align:right}}td:nth-child(-n+2),th{{text-align:left}}
figure{{display:inline-block;margin:8px;max-width:100%}}img{{max-width:100%}}tr.fail td{{background:#fff6f4}}</style></head><body>
<h1>GeGS benchmark <code>{html.escape(run)}</code></h1>
<p>{len(doc['pairs'])} pairs; methods {html.escape(', '.join(methods))}; sources {html.escape(', '.join(meta.get('specs') or []))};
updated {html.escape(str(meta.get('updated', '')))}{f'; wall time {wall_s:.0f} s' if wall_s else ''}.
RR rmse: RMSE &lt; 0.2 m over ground-truth correspondences (eq. 27-28; gt.info on 3DMatch); RR 15°/30cm:
RRE &lt; 15° and RTE &lt; 30 cm. IR / FMR / PIR on each method's own correspondences (eq. 25, 26, 29).</p>
<h2>Results</h2>{_table_html(md)}
<h2>Plots</h2>{imgs}
<h2>Failures and worst 10%</h2><p>Each link opens the pair in the debugger as a job with the benchmark's exact
config (start it with <code>gegs-app --bench {html.escape(str(out))}</code>).</p>
<table id="failures"><thead><tr><th>method</th><th>pair</th><th>why</th><th>RRE °</th><th>RTE cm</th><th></th></tr></thead>
<tbody>{frows}</tbody></table>
<details id="every-pair"><summary>Every pair ({len([r for r in rows if "@ransac" not in r["method"]])} rows)</summary>
{_table_html(chr(10).join(per_md[2:]))}</details></body></html>"""
    (out / "index.html").write_text(page)
    return out / "index.html"


def _n(v, scale=1.0) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v * scale:.2f}"

