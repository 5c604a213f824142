"""A procedural room: floor, walls, optional ceiling and furniture as Open3D meshes in one ray-casting scene, each part with its texture.

Part of :mod:`gegs.data.synthetic` (its docstring describes the whole generator)."""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gegs.data.synthetic.config import SynthConfig, _streams
from gegs.data.synthetic.textures import Texture
from gegs.errors import ConfigError


@dataclass
class SceneObject:
    """One textured object: its legacy Open3D meshes (world frame) and its texture."""

    name: str
    kind: str
    meshes: list[Any]
    texture: Texture
    footprint: tuple[float, float, float, float] | None = None  # (x0, y0, x1, y1) for furniture
    top: float = 0.0  # height of its top (m)


@dataclass
class Scene:
    """A procedural room: ``size`` (Lx, Ly, H) with the floor at z = 0 and the room in
    [0, Lx] x [0, Ly] x [0, H]; ``objects`` (room surfaces then furniture); point ``lights`` (L, 3)
    with ``light_power`` (L,). The ray caster is built on first use."""

    size: tuple[float, float, float]
    objects: list[SceneObject]
    lights: np.ndarray
    light_power: np.ndarray
    seed_info: str = ""
    _raycaster: Any = field(default=None, repr=False)
    _geom_to_obj: np.ndarray | None = field(default=None, repr=False)

    @property
    def raycaster(self) -> Any:
        if self._raycaster is None:
            import open3d as o3d

            rc = o3d.t.geometry.RaycastingScene()
            g2o = []
            for oi, obj in enumerate(self.objects):
                for m in obj.meshes:
                    gid = rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
                    if gid != len(g2o):
                        raise RuntimeError("unexpected geometry id order from RaycastingScene")
                    g2o.append(oi)
            self._raycaster = rc
            self._geom_to_obj = np.asarray(g2o, dtype=np.int64)
        return self._raycaster

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        """Cast rays; returns ``t`` (N,) hit parameter in units of the direction length (inf on a
        miss), ``obj`` (N,) object index (-1 on a miss) and ``normal`` (N, 3)."""
        import open3d as o3d

        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        out = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        t = out["t_hit"].numpy().astype(np.float64)
        gid = out["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        obj = np.full(len(t), -1, dtype=np.int64)
        obj[hit] = self._geom_to_obj[gid[hit]]
        return {"t": t, "obj": obj, "normal": out["primitive_normals"].numpy().astype(np.float64)}

    def shade(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        """View-independent diffuse lighting factor (N,) at points ``p`` with normals ``n``."""
        s = np.full(len(p), 0.55)
        for lp, power in zip(self.lights, self.light_power, strict=True):
            d = lp - p
            dist = np.linalg.norm(d, axis=1) + 1e-9
            cos = np.abs(np.einsum("ij,ij->i", n, d)) / dist
            s += power * cos / (1.0 + (dist / 2.5) ** 2)
        return s

    def free(self, xy: np.ndarray, margin: float = 0.3, z: float | None = None) -> bool:
        """Whether a camera at ``xy`` (and height ``z``) is inside the room, ``margin`` from walls,
        and outside every furniture footprint grown by ``margin`` (unless above its top)."""
        Lx, Ly, _ = self.size
        x, y = float(xy[0]), float(xy[1])
        if not (margin <= x <= Lx - margin and margin <= y <= Ly - margin):
            return False
        for obj in self.objects:
            if obj.footprint is None:
                continue
            if z is not None and z > obj.top + 0.5:
                continue
            x0, y0, x1, y1 = obj.footprint
            if x0 - margin <= x <= x1 + margin and y0 - margin <= y <= y1 + margin:
                return False
        return True


def _box(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float) -> Any:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, z1 - z0)
    m.translate((x0, y0, z0))
    return m


def _cylinder(x: float, y: float, z0: float, r: float, h: float) -> Any:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=h, resolution=32, split=1)
    m.translate((x, y, z0 + h / 2))
    return m


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.asarray(colorsys.hsv_to_rgb(h % 1.0, s, v))


def _rand_color(rng: np.random.Generator, s: tuple[float, float] = (0.2, 0.8),
                v: tuple[float, float] = (0.35, 0.95)) -> np.ndarray:
    return _hsv(rng.uniform(), rng.uniform(*s), rng.uniform(*v))


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _in_plane_dir(rng: np.random.Generator, normal: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(normal, a))
    w = np.cross(normal, u)
    th = rng.uniform(0, np.pi)
    return _unit(np.cos(th) * u + np.sin(th) * w)


def _seed_of(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**31 - 1))


def _floor_texture(rng: np.random.Generator, Lx: float, Ly: float) -> Texture:
    kind = rng.choice(["checker", "planks", "patches", "wood_tiles"])
    seed = _seed_of(rng)
    if kind == "checker":
        c0 = _rand_color(rng, (0.0, 0.4), (0.6, 0.95))
        c1 = _rand_color(rng, (0.1, 0.7), (0.15, 0.55))
        period = rng.uniform(0.3, 0.6)
        P = {"c0": c0, "c1": c1, "period": period, "offset": rng.uniform(0, period, 3),
             "grout": rng.uniform(0.004, 0.01), "grout_color": _rand_color(rng, (0, 0.2), (0.3, 0.6)),
             "grout_axes": (0, 1)}
        return Texture("checker", P, grain=0.06, grain_freq=5.0, seed=seed)
    if kind == "planks":
        along = np.array([1.0, 0.0, 0.0]) if rng.uniform() < 0.5 else np.array([0.0, 1.0, 0.0])
        across = np.array([along[1], along[0], 0.0])
        P = {"c0": _hsv(rng.uniform(0.04, 0.11), rng.uniform(0.45, 0.75), rng.uniform(0.45, 0.8)),
             "along": along, "across": across, "width": rng.uniform(0.1, 0.22),
             "length": rng.uniform(0.9, 1.8), "tint": rng.uniform(0.12, 0.28), "seed": seed}
        return Texture("planks", P, grain=0.0, seed=seed)
    if kind == "patches":
        k = int(rng.integers(25, 60))
        centers = np.column_stack([rng.uniform(0, Lx, k), rng.uniform(0, Ly, k), np.zeros(k)])
        base_h = rng.uniform()
        colors = np.array([_hsv(base_h + rng.normal(0, 0.12), rng.uniform(0.2, 0.7), rng.uniform(0.3, 0.9))
                           for _ in range(k)])
        return Texture("patches", {"centers": centers, "colors": colors}, grain=0.08, seed=seed)
    # large checker of two wood tones with wood grain via stripes of warped noise
    P = {"c0": _hsv(rng.uniform(0.05, 0.1), 0.6, rng.uniform(0.35, 0.55)),
         "c1": _hsv(rng.uniform(0.06, 0.12), 0.45, rng.uniform(0.6, 0.85)),
         "period": rng.uniform(0.4, 0.8), "offset": rng.uniform(0, 1, 3), "grout": 0.0}
    return Texture("checker", P, grain=0.15, grain_freq=9.0, seed=seed)


def _wall_texture(rng: np.random.Generator, normal: np.ndarray, feature: bool, H: float) -> Texture:
    seed = _seed_of(rng)
    paint = _rand_color(rng, (0.05, 0.35), (0.65, 0.95))
    if feature:
        kind = rng.choice(["stripes", "patches", "gradient"])
    else:
        kind = rng.choice(["plain", "gradient"])
    if kind == "plain":  # painted, with blotchy large-scale unevenness
        tex = Texture("plain", {"c0": paint}, grain=0.12, grain_freq=1.2, seed=seed)
    elif kind == "gradient":
        dirn = _in_plane_dir(rng, normal)
        P = {"c0": paint, "c1": _rand_color(rng, (0.1, 0.6), (0.4, 0.9)), "dir": dirn,
             "offset": rng.uniform(-1, 1), "length": rng.uniform(1.5, 4.0), "warp": 0.3, "seed": seed}
        tex = Texture("gradient", P, grain=0.05, seed=seed)
    elif kind == "stripes":
        vertical = rng.uniform() < 0.6
        dirn = _unit(np.cross(normal, [0, 0, 1])) if vertical else np.array([0.0, 0.0, 1.0])
        P = {"c0": paint, "c1": _rand_color(rng, (0.2, 0.7), (0.3, 0.85)), "dir": dirn,
             "period": rng.uniform(0.12, 0.5), "duty": rng.uniform(0.3, 0.6), "warp": 0.0, "seed": seed}
        tex = Texture("stripes", P, grain=0.04, seed=seed)
    else:
        tex = Texture("patches", {}, grain=0.05, seed=seed)  # filled in by the caller (needs extent)
    return tex


def _posters(rng: np.random.Generator, center_line: np.ndarray, normal: np.ndarray, along: np.ndarray,
             wall_len: float, H: float, n: int) -> list[dict[str, Any]]:
    out = []
    for _ in range(n):
        hu, hv = rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.5)
        s = rng.uniform(hu + 0.1, max(hu + 0.11, wall_len - hu - 0.1))
        z = rng.uniform(max(0.9, hv + 0.3), max(0.91, H - hv - 0.2))
        style = str(rng.choice(["grid", "rings", "bands"]))
        k = int(rng.integers(3, 7))
        P = {"center": center_line + along * s + np.array([0, 0, z]), "u": along,
             "v": np.array([0.0, 0.0, 1.0]), "normal": normal, "half": (hu, hv), "style": style,
             "colors": np.array([_rand_color(rng, (0.3, 1.0), (0.2, 1.0)) for _ in range(k)]),
             "frame": _rand_color(rng, (0.0, 0.3), (0.05, 0.9)), "frame_width": rng.uniform(0.01, 0.04),
             "cells": (int(rng.integers(2, 5)), int(rng.integers(2, 5))), "cx": rng.uniform(0.2, 0.8),
             "cy": rng.uniform(0.2, 0.8), "freq": rng.uniform(3.0, 8.0),
             "dx": rng.uniform(-1, 1), "dy": rng.uniform(-1, 1)}
        out.append(P)
    return out


def _furniture_texture(rng: np.random.Generator, origin: np.ndarray, axis: np.ndarray) -> Texture:
    seed = _seed_of(rng)
    kind = rng.choice(["wood", "wood", "plain", "stripes", "checker"])
    if kind == "wood":
        P = {"c0": _hsv(rng.uniform(0.04, 0.1), rng.uniform(0.5, 0.8), rng.uniform(0.25, 0.45)),
             "c1": _hsv(rng.uniform(0.06, 0.12), rng.uniform(0.35, 0.6), rng.uniform(0.55, 0.85)),
             "origin": origin + rng.normal(0, 0.3, 3), "axis": axis, "freq": rng.uniform(8, 20), "seed": seed}
        return Texture("wood", P, grain=0.03, seed=seed)
    if kind == "plain":
        return Texture("plain", {"c0": _rand_color(rng)}, grain=0.06, seed=seed)
    if kind == "stripes":
        P = {"c0": _rand_color(rng), "c1": _rand_color(rng), "dir": _unit(rng.normal(size=3)),
             "period": rng.uniform(0.05, 0.2), "duty": 0.5, "warp": 0.2, "seed": seed}
        return Texture("stripes", P, grain=0.04, seed=seed)
    P = {"c0": _rand_color(rng), "c1": _rand_color(rng), "period": rng.uniform(0.05, 0.15),
         "offset": rng.uniform(0, 1, 3), "grout": 0.0}
    return Texture("checker", P, grain=0.04, seed=seed)


def make_scene(seed: int | np.random.Generator = 0, config: SynthConfig | None = None) -> Scene:
    """Build a procedural room deterministically from ``seed`` (an int: the same scene that
    :func:`make_pair` builds for that seed) or from a numpy Generator.

    Args:
        seed: int >= 0 or ``np.random.Generator``.
        config: room size / furniture / ceiling ranges (defaults: ``SynthConfig()``).
    """
    config = config.validate() if config is not None else SynthConfig()
    if isinstance(seed, np.random.Generator):
        rng = seed
        info = "generator"
    else:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"make_scene: seed must be an int >= 0 or a numpy Generator, got {seed!r}")
        rng = np.random.default_rng(_streams(int(seed))["scene"])
        info = f"seed {int(seed)}"

    Lx = float(rng.uniform(*config.room_x))
    Ly = float(rng.uniform(*config.room_y))
    H = float(rng.uniform(*config.room_height))
    th = 0.1
    objects: list[SceneObject] = []
    objects.append(SceneObject("floor", "floor", [_box(-th, -th, -th, Lx + th, Ly + th, 0.0)],
                               _floor_texture(rng, Lx, Ly)))
    if config.ceiling:
        ct = Texture("plain", {"c0": _rand_color(rng, (0.0, 0.1), (0.85, 0.97))}, grain=0.03,
                     seed=_seed_of(rng))
        objects.append(SceneObject("ceiling", "ceiling", [_box(-th, -th, H, Lx + th, Ly + th, H + th)], ct))

    # walls: (name, mesh, inward normal, a point at floor level at the wall's start, along, length)
    walls = [
        ("wall_x0", _box(-th, -th, -th, 0.0, Ly + th, H + th), np.array([1.0, 0, 0]),
         np.array([0.0, 0, 0]), np.array([0, 1.0, 0]), Ly),
        ("wall_x1", _box(Lx, -th, -th, Lx + th, Ly + th, H + th), np.array([-1.0, 0, 0]),
         np.array([Lx, 0, 0]), np.array([0, 1.0, 0]), Ly),
        ("wall_y0", _box(-th, -th, -th, Lx + th, 0.0, H + th), np.array([0, 1.0, 0]),
         np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), Lx),
        ("wall_y1", _box(-th, Ly, -th, Lx + th, Ly + th, H + th), np.array([0, -1.0, 0]),
         np.array([0.0, Ly, 0]), np.array([1.0, 0, 0]), Lx),
    ]
    n_feature = int(rng.integers(2, 4))
    feature_walls = set(rng.permutation(4)[:n_feature].tolist())
    for wi, (name, mesh, normal, start, along, length) in enumerate(walls):
        tex = _wall_texture(rng, normal, wi in feature_walls, H)
        if tex.kind == "patches":
            k = int(rng.integers(12, 30))
            s = rng.uniform(0, length, k)
            z = rng.uniform(0, H, k)
            centers = start[None, :] + s[:, None] * along[None, :] + z[:, None] * np.array([0, 0, 1.0])
            tex.params = {"centers": centers,
                          "colors": np.array([_rand_color(rng, (0.1, 0.7), (0.4, 0.95)) for _ in range(k)])}
        n_post = int(rng.integers(1, 4))
        tex.posters = _posters(rng, start, normal, along, length, H, n_post)
        objects.append(SceneObject(name, "wall", [mesh], tex))

    # furniture, axis-aligned, non-overlapping footprints
    lo, hi = config.n_furniture
    n_furn = int(rng.integers(int(lo), int(hi) + 1))
    rects: list[tuple[float, float, float, float]] = []

    def fits(r: tuple[float, float, float, float]) -> bool:
        x0, y0, x1, y1 = r
        if x0 < 0 or y0 < 0 or x1 > Lx or y1 > Ly:
            return False
        return all(x1 + 0.1 <= a0 or a1 + 0.1 <= x0 or y1 + 0.1 <= b0 or b1 + 0.1 <= y0
                   for a0, b0, a1, b1 in rects)

    def against_wall(w: float, d: float) -> tuple[float, float, float, float, np.ndarray]:
        side = int(rng.integers(0, 4))
        if side == 0:
            y = rng.uniform(0, Ly - w)
            return 0.0, y, d, y + w, np.array([0, 1.0, 0])
        if side == 1:
            y = rng.uniform(0, Ly - w)
            return Lx - d, y, Lx, y + w, np.array([0, 1.0, 0])
        if side == 2:
            x = rng.uniform(0, Lx - w)
            return x, 0.0, x + w, d, np.array([1.0, 0, 0])
        x = rng.uniform(0, Lx - w)
        return x, Ly - d, x + w, Ly, np.array([1.0, 0, 0])

    for fi in range(n_furn):
        kind = str(rng.choice(["cabinet", "shelf", "table", "crate", "cylinder"], p=[0.25, 0.2, 0.25, 0.15, 0.15]))
        for _try in range(40):
            if kind in ("cabinet", "shelf"):
                w = rng.uniform(0.5, 1.3)
                d = rng.uniform(0.35, 0.6) if kind == "cabinet" else rng.uniform(0.28, 0.4)
                x0, y0, x1, y1, along = against_wall(w, d)
            elif kind == "table":
                w, d = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0)
                if rng.uniform() < 0.5:
                    w, d = d, w
                x0, y0 = rng.uniform(0.3, Lx - w - 0.3), rng.uniform(0.3, Ly - d - 0.3)
                x1, y1 = x0 + w, y0 + d
                along = np.array([1.0, 0, 0]) if w > d else np.array([0, 1.0, 0])
            elif kind == "crate":
                w, d = rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.7)
                x0, y0 = rng.uniform(0.1, Lx - w - 0.1), rng.uniform(0.1, Ly - d - 0.1)
                x1, y1 = x0 + w, y0 + d
                along = np.array([1.0, 0, 0])
            else:
                r = rng.uniform(0.1, 0.3)
                cx, cy = rng.uniform(r + 0.1, Lx - r - 0.1), rng.uniform(r + 0.1, Ly - r - 0.1)
                x0, y0, x1, y1 = cx - r, cy - r, cx + r, cy + r
                along = np.array([0, 0, 1.0])
            if fits((x0, y0, x1, y1)):
                break
        else:
            continue
        rects.append((x0, y0, x1, y1))
        center = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
        tex = _furniture_texture(rng, center, along)
        meshes = []
        if kind == "cabinet":
            h = rng.uniform(0.6, 2.0)
            meshes.append(_box(x0, y0, 0.0, x1, y1, h))
            top = h
        elif kind == "shelf":
            h = rng.uniform(1.2, 2.1)
            t = 0.025
            open_axis = 0 if (x1 - x0) < (y1 - y0) else 1  # the short side faces the room
            if open_axis == 0:  # along y, sides at y0/y1
                meshes += [_box(x0, y0, 0, x1, y0 + t, h), _box(x0, y1 - t, 0, x1, y1, h)]
                back = (x0, y0, 0, x0 + t, y1, h) if x0 < 0.05 else (x1 - t, y0, 0, x1, y1, h)
            else:
                meshes += [_box(x0, y0, 0, x0 + t, y1, h), _box(x1 - t, y0, 0, x1, y1, h)]
                back = (x0, y0, 0, x1, y0 + t, h) if y0 < 0.05 else (x0, y1 - t, 0, x1, y1, h)
            meshes.append(_box(*back))
            n_boards = int(rng.integers(3, 6))
            for b in range(n_boards + 1):
                z = b * (h - t) / n_boards
                meshes.append(_box(x0, y0, z, x1, y1, z + t))
            top = h
            # books on the boards: a separate object with color patches
            books = []
            book_colors = []
            for b in range(n_boards):
                z = b * (h - t) / n_boards + t
                gap = (h - t) / n_boards - t
                span_lo, span_hi = (y0 + t, y1 - t) if open_axis == 0 else (x0 + t, x1 - t)
                pos = span_lo + rng.uniform(0, 0.1)
                while pos < span_hi - 0.05:
                    bw = rng.uniform(0.02, 0.06)
                    bh = rng.uniform(0.5, 0.9) * gap
                    if pos + bw > span_hi:
                        break
                    if rng.uniform() < 0.8:
                        if open_axis == 0:
                            bx0, bx1 = (x0 + t, x1 - rng.uniform(0, 0.08)) if x0 < 0.05 else (
                                x0 + rng.uniform(0, 0.08), x1 - t)
                            books.append(_box(bx0, pos, z, bx1, pos + bw, z + bh))
                        else:
                            by0, by1 = (y0 + t, y1 - rng.uniform(0, 0.08)) if y0 < 0.05 else (
                                y0 + rng.uniform(0, 0.08), y1 - t)
                            books.append(_box(pos, by0, z, pos + bw, by1, z + bh))
                        c = np.array([(x0 + x1) / 2, (y0 + y1) / 2, z + bh / 2])
                        if open_axis == 0:
                            c[1] = pos + bw / 2
                        else:
                            c[0] = pos + bw / 2
                        book_colors.append((c, _rand_color(rng, (0.3, 0.9), (0.2, 0.9))))
                    pos += bw + rng.uniform(0.0, 0.02)
            if books:
                centers = np.array([c for c, _ in book_colors])
                colors = np.array([col for _, col in book_colors])
                btex = Texture("patches", {"centers": centers, "colors": colors}, grain=0.05,
                               seed=_seed_of(rng))
                objects.append(SceneObject(f"books_{fi}", "books", books, btex))
        elif kind == "table":
            h = rng.uniform(0.7, 0.78)
            t = 0.04
            leg = 0.05
            meshes.append(_box(x0, y0, h - t, x1, y1, h))
            for lx, ly in ((x0, y0), (x1 - leg, y0), (x0, y1 - leg), (x1 - leg, y1 - leg)):
                meshes.append(_box(lx, ly, 0.0, lx + leg, ly + leg, h - t))
            top = h
        elif kind == "crate":
            h = rng.uniform(0.3, 0.8)
            meshes.append(_box(x0, y0, 0.0, x1, y1, h))
            top = h
        else:
            r = (x1 - x0) / 2
            h = H if rng.uniform() < 0.25 else rng.uniform(0.3, 1.2)
            meshes.append(_cylinder((x0 + x1) / 2, (y0 + y1) / 2, 0.0, r, h))
            top = h
        objects.append(SceneObject(f"{kind}_{fi}", kind, meshes, tex, footprint=(x0, y0, x1, y1), top=top))

    n_lights = int(rng.integers(1, 4))
    lights = np.column_stack([rng.uniform(0.2 * Lx, 0.8 * Lx, n_lights), rng.uniform(0.2 * Ly, 0.8 * Ly, n_lights),
                              np.full(n_lights, H - 0.15)])
    power = rng.uniform(0.3, 0.7, n_lights)
    power *= 0.9 / power.sum()
    return Scene((Lx, Ly, H), objects, lights, power, seed_info=info)
