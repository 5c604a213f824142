"""Register two Open3D point clouds with GeGS and draw the result (source orange, target blue).

    python examples/register_open3d.py                            # the built-in synthetic demo pair
    python examples/register_open3d.py SRC.ply TGT.pcd --out aligned.png [--no-fine]

Prints the 4x4 mapping SRC into TGT's frame, then Open3D's fitness and inlier RMSE, and writes a PNG of
two views of the same scene: the clouds as given, and after registration, in the colors of Open3D's
``draw_registration_result``. It is drawn with numpy and Pillow alone (an orthographic point splat with
a depth buffer), so it works headless on any machine: Open3D's offscreen renderer needs EGL or Vulkan,
which a plain server does not have. Exit status: 0 registered, 3 no trustworthy pose, 2 bad input.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import open3d as o3d
from PIL import Image, ImageDraw, ImageFont

import gegs
from gegs.viz import point_spacing

SOURCE_COLOR = (1.0, 0.706, 0.0)  # Open3D's tutorials: source orange, target blue
TARGET_COLOR = (0.0, 0.651, 0.929)


def view_basis(xyz: np.ndarray) -> np.ndarray:
    """Rows: image right, image down, viewing direction (right-handed, like a camera), from the cloud's
    principal axes; the view looks away from the origin (where a scan's sensor sits)."""
    centred = xyz - xyz.mean(0)
    _, _, vt = np.linalg.svd(centred[:: max(1, len(xyz) // 20000)], full_matrices=False)
    right, down = vt[0], vt[1]
    forward = np.cross(right, down)
    if xyz.mean(0) @ forward < 0:
        down, forward = -down, -forward
    return np.stack([right, down, forward])


def splat(clouds: list[tuple[np.ndarray, tuple[float, float, float]]], basis: np.ndarray,
          size: tuple[int, int] = (480, 360), spacing: float = 0.01) -> Image.Image:
    """An orthographic render of ``(xyz, color)`` clouds: square splats about ``spacing`` (m) wide,
    nearest point wins, far points darker (a depth cue), on white."""
    w, h = size
    xyz = np.concatenate([c for c, _ in clouds]).astype(np.float64) @ basis.T
    rgb = np.concatenate([np.tile(np.asarray(col, np.float64), (len(c), 1)) for c, col in clouds])
    lo, hi = xyz.min(0), xyz.max(0)
    scale = min((w - 24) / max(hi[0] - lo[0], 1e-9), (h - 24) / max(hi[1] - lo[1], 1e-9))  # px per metre
    point_px = int(np.clip(np.ceil(spacing * scale), 2, 8))
    u0 = (w - scale * (hi[0] - lo[0])) / 2
    v0 = (h - scale * (hi[1] - lo[1])) / 2
    u = np.round(u0 + scale * (xyz[:, 0] - lo[0])).astype(np.int64)
    v = np.round(v0 + scale * (xyz[:, 1] - lo[1])).astype(np.int64)
    depth = (xyz[:, 2] - lo[2]) / max(hi[2] - lo[2], 1e-9)
    shaded = rgb * (1.0 - 0.45 * depth[:, None])
    pix, dep, col = [], [], []
    for dv in range(point_px):
        for du in range(point_px):
            uu, vv = u + du - point_px // 2, v + dv - point_px // 2
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            pix.append(vv[ok] * w + uu[ok])
            dep.append(depth[ok])
            col.append(shaded[ok])
    pix, dep, col = np.concatenate(pix), np.concatenate(dep), np.concatenate(col)
    order = np.lexsort((dep, pix))  # by pixel, nearest first
    first = np.unique(pix[order], return_index=True)[1]
    winners = order[first]
    image = np.full((h * w, 3), 255, np.uint8)
    image[pix[winners]] = np.clip(col[winners] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return Image.fromarray(image.reshape(h, w, 3))


def draw_registration_result(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud,
                             transformation: np.ndarray, title: str = "") -> Image.Image:
    """Two panels, as given and registered, seen from the same (the target's) viewpoint."""
    src = np.asarray(source.points)
    tgt = np.asarray(target.points)
    T = np.asarray(transformation)
    moved = src @ T[:3, :3].T + T[:3, 3]
    basis = view_basis(tgt)
    spacing = point_spacing(tgt)
    panels = [("as given", splat([(src, SOURCE_COLOR), (tgt, TARGET_COLOR)], basis, spacing=spacing)),
              ("registered", splat([(moved, SOURCE_COLOR), (tgt, TARGET_COLOR)], basis, spacing=spacing))]
    w, h = panels[0][1].size
    sheet = Image.new("RGB", (2 * w, h + 24), "white")
    draw = ImageDraw.Draw(sheet)
    try:
        font = ImageFont.load_default(size=14)
    except TypeError:  # Pillow < 10.1: the bitmap font
        font = ImageFont.load_default()
    for k, (name, panel) in enumerate(panels):
        sheet.paste(panel, (k * w, 24))
        draw.text((k * w + 8, 4), name + (f": {title}" if title and k else ""), fill=(0, 0, 0), font=font)
    return sheet


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", nargs="?", help="source cloud (any format Open3D reads)")
    ap.add_argument("target", nargs="?", help="target cloud")
    ap.add_argument("--out", default="aligned.png", help="PNG to write (default aligned.png)")
    ap.add_argument("--no-fine", action="store_true", help="the coarse stage only (faster)")
    args = ap.parse_args(argv)
    if (args.source is None) != (args.target is None):
        ap.error("give both SOURCE and TARGET, or neither (the built-in demo pair)")
    if args.source is not None:
        source = o3d.io.read_point_cloud(args.source)
        target = o3d.io.read_point_cloud(args.target)
    else:
        from gegs.data.synthetic import demo_pair

        demo = demo_pair()
        source, target = demo.src.to_open3d(), demo.tgt.to_open3d()

    config = gegs.RegistrationConfig()
    config.fine.enabled = not args.no_fine
    try:
        result = gegs.register(source, target, config=config)
    except gegs.GegsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(np.array2string(result.transformation, precision=6, suppress_small=True))
    print(f"success: {result.success} ({result.reason})")
    print(f"fitness {result.fitness:.4f}, inlier_rmse {result.inlier_rmse:.4f} m "
          f"(at {result.max_correspondence_distance:g} m)")
    title = f"fitness {result.fitness:.3f}, inlier rmse {result.inlier_rmse * 1000:.1f} mm"
    draw_registration_result(source, target, result.transformation, title).save(args.out)
    print(f"wrote {args.out}")
    return 0 if result.success else 3


if __name__ == "__main__":
    sys.exit(main())
