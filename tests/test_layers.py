"""Imports go one way (issue #24): geometry -> model -> registration -> pipeline -> api / cli / bench /
train, and gegs/ never imports app/. Walks every import statement of the package (function-level ones
too: a lazy import is still a dependency)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "gegs"

# A part may import parts of its own rank or lower. Rank 0 is the shared base every part may use.
RANK = {
    "errors": 0, "config": 0, "types": 0, "geometry": 0, "io": 0, "metrics": 0, "baselines": 0, "events": 0,
    "viz": 0, "_open3d": 0, "_malloc": 0, "weights": 0, "files": 0,
    "render": 1,
    "model": 2,
    "registration": 3,
    "warmup": 4, "pipeline": 4, "recording": 4,
    "data": 5,
    "api": 6, "bench": 6, "train": 6, "cli": 6, "__init__": 7,
}


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "gegs":  # from gegs import metrics
                yield from (f"gegs.{a.name}" for a in node.names)
            else:
                yield node.module
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names)


def edges():
    for f in sorted(ROOT.rglob("*.py")):
        rel = f.relative_to(ROOT.parent).with_suffix("")
        src = _part(".".join(rel.parts)) if rel.parts[-1] != "__init__" or len(rel.parts) > 2 else "__init__"
        for m in _imports(f):
            if m == "app" or m.startswith("app."):
                yield f, src, "app"
            elif m.startswith("gegs."):
                yield f, src, _part(m)


def test_every_part_has_a_rank():
    parts = {p.stem if p.is_file() else p.name for p in ROOT.iterdir()
             if (p.suffix == ".py" or (p.is_dir() and (p / "__init__.py").exists()))}
    assert parts <= set(RANK), f"parts without a layer: {sorted(parts - set(RANK))}"


def test_imports_go_one_way():
    bad = [f"{f.relative_to(ROOT.parent)}: {src} imports {dst}" for f, src, dst in edges()
           if dst == "app" or (dst != src and RANK[dst] > RANK[src])]
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


def test_the_walk_sees_lazy_imports(tmp_path):
    """The check can fail: a function-level import of train from registration is found."""
    f = tmp_path / "x.py"
    f.write_text("def g():\n    from gegs.train.loop import train\n    import app.main\n")
    assert list(_imports(f)) == ["gegs.train.loop", "app.main"]
