"""Writing clouds in every format :func:`~gegs.io.read_cloud` reads, so that it reads them back.

Writers are small and validate nothing (the cloud is already a :class:`PointCloud`); they are kept apart
from the readers, which are where the care goes, and share only the list of supported extensions.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from gegs.errors import InputError
from gegs.io.limits import _short
from gegs.io.read import SUPPORTED_EXTENSIONS
from gegs.types import PointCloud


def _rgb_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.asarray(rgb, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


def write_ply(path: str | Path, cloud: PointCloud, binary: bool = True) -> None:
    """Write ``cloud`` as a PLY: float32 x y z, plus uchar red green blue (rounded) when it has color.

    ``read_cloud`` gives back the positions exactly and the colors to within 1/255. ``binary=False``
    writes ASCII with 9 significant digits (exact for float32).
    """
    xyz = np.ascontiguousarray(cloud.xyz, dtype=np.float32).reshape(-1, 3)
    n = xyz.shape[0]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    props = ["property float x", "property float y", "property float z"]
    if cloud.rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    fmt = "binary_little_endian" if binary else "ascii"
    header = "\n".join(["ply", f"format {fmt} 1.0", "comment written by gegs", f"element vertex {n}", *props,
                        "end_header"]) + "\n"
    if binary:
        rec = np.empty(n, dtype=fields)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if cloud.rgb is not None:
            c = _rgb_uint8(cloud.rgb)
            rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
        body = rec.tobytes()
    else:
        buf = io.StringIO()
        if cloud.rgb is not None:
            table = np.hstack([xyz.astype(np.float64), _rgb_uint8(cloud.rgb).astype(np.float64)])
            np.savetxt(buf, table, fmt=["%.9g"] * 3 + ["%d"] * 3)
        else:
            np.savetxt(buf, xyz.astype(np.float64), fmt="%.9g")
        body = buf.getvalue().encode("ascii")
    _write_bytes(path, header.encode("ascii") + body)


def _write_bytes(path: str | Path, data: bytes) -> None:
    try:
        Path(path).write_bytes(data)
    except OSError as e:
        raise InputError(str(path), f"cannot write file: {_short(e)}") from e


def write_cloud(path: str | Path, cloud: PointCloud) -> None:
    """Write ``cloud`` in the format given by the extension, so that :func:`read_cloud` reads it back.

    ``.ply`` (binary, see :func:`write_ply`), ``.pcd`` (binary, via Open3D; colors as 8-bit),
    ``.npy`` ((N, 6) xyz+rgb or (N, 3) float32), ``.npz`` (``xyz`` and ``rgb``), ``.xyzrgb``/``.txt``
    (3 or 6 columns, 9 significant digits), ``.pth`` (``torch.save`` of a dict of ``xyz``/``rgb`` tensors).
    """
    p = Path(path)
    ext = p.suffix.lower()
    xyz = np.ascontiguousarray(cloud.xyz, dtype=np.float32)
    rgb = None if cloud.rgb is None else np.ascontiguousarray(cloud.rgb, dtype=np.float32)
    if ext == ".ply":
        write_ply(p, cloud)
        return
    try:
        if ext == ".npy":
            with open(p, "wb") as f:
                np.save(f, xyz if rgb is None else np.hstack([xyz, rgb]))
        elif ext == ".npz":
            arrays = {"xyz": xyz} if rgb is None else {"xyz": xyz, "rgb": rgb}
            with open(p, "wb") as f:
                np.savez(f, **arrays)
        elif ext in (".xyzrgb", ".txt"):
            table = xyz if rgb is None else np.hstack([xyz, rgb])
            np.savetxt(p, table.astype(np.float64), fmt="%.9g")
        elif ext == ".pcd":
            import open3d as o3d

            pc = o3d.geometry.PointCloud()
            pc.points = o3d.utility.Vector3dVector(xyz.astype(np.float64))
            if rgb is not None:
                pc.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64))
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
                ok = o3d.io.write_point_cloud(str(p), pc, write_ascii=False)
            if not ok:
                raise InputError(str(path), "cannot write file: Open3D failed to write the PCD")
        elif ext == ".pth":
            import torch

            obj = {"xyz": torch.from_numpy(xyz)}
            if rgb is not None:
                obj["rgb"] = torch.from_numpy(rgb)
            torch.save(obj, p)
        else:
            raise InputError(str(path), "unknown file extension for writing",
                             expected=f"one of {', '.join(SUPPORTED_EXTENSIONS)}", got=repr(ext) if ext else "none")
    except OSError as e:
        raise InputError(str(path), f"cannot write file: {_short(e)}") from e
