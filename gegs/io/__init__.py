"""Reading and writing colored point clouds, and reading rigid transforms, with strict validation.

Why this package is more than a thin wrapper around ``open3d.io``:

- **Open3D does not fail loudly.** ``o3d.io.read_point_cloud`` returns an *empty* cloud for a missing or
  garbage file and, worse, for a truncated binary PLY or an ASCII PLY whose header claims more vertices
  than the body holds it returns the *claimed* number of points, padded with zeros or garbage (it only
  logs "Read PLY failed"). A truncated PCD comes back empty. So for ``.ply`` and ``.pcd`` we parse the
  header ourselves, check that the body can hold what the header promises, and only then let Open3D
  read it, comparing its point count against the header.
- **Open3D's colors are not what the file says.** It divides every ``red/green/blue`` PLY property by
  255 whatever its type (a float color of 0.5 comes back as 0.00196, a ushort 65535 as 257), and it
  ignores properties named ``r/g/b``. Whether a file has color is therefore decided from the header,
  never from the values, and raw values are recovered before the common color rules are applied.
- **Pickles execute code.** ``.pth`` files from 3DMatch-era code are legacy ``torch.save`` streams that
  wrap numpy arrays; they are read with a restricted unpickler that only rebuilds numpy arrays. Modern
  zip-format files go through ``torch.load(weights_only=True)``. ``.npy``/``.npz`` are loaded with
  ``allow_pickle=False``.
- **Every user mistake is an** :class:`~gegs.errors.InputError` naming the file, the field, what was
  expected and what was found; parser exceptions are wrapped, never shown as tracebacks.

Common rules applied to every format (see :func:`read_cloud`): NaN/Inf points are dropped with a warning,
too few points or coordinates that are not plausibly metres are refused, integer colors are scaled by
1/255, float colors in (1, 255] are treated as 0-255 with a warning, NaN colors become 0.5 grey.

Hostile files are bounded before they cost anything: a cloud may hold at most :func:`max_points_limit`
points (``DEFAULT_MAX_POINTS``, ``$GEGS_MAX_POINTS`` or ``max_points=``), checked from the PLY/PCD header,
the ``.npy`` header or each ``.npz`` member's header *before* the body is read or inflated; PLY/PCD headers
are at most ``HEADER_LIMIT`` bytes; and every token taken from a file and quoted in a message is clipped
(:func:`clip_token`), so a message stays one short line whatever the file holds.

The package, one job per module (everything public is re-exported here, so ``from gegs.io import ...``
is the way in):

- :mod:`~gegs.io.limits`: the caps (``DEFAULT_*``, ``HEADER_LIMIT``, :func:`max_points_limit`), the
  point-count, inflated-size and :func:`check_coordinate_range` checks, and :func:`clip_token`.
- :mod:`~gegs.io.arrays`: the array checks every reader shares (dtype, columns, colors) and ``_finish``,
  which applies the common rules and builds the :class:`~gegs.types.PointCloud`.
- :mod:`~gegs.io.ply`, :mod:`~gegs.io.pcd` (with :mod:`~gegs.io.open3d_formats`, what the two share),
  :mod:`~gegs.io.numpy_files` (``.npy``/``.npz``, :func:`read_npy_header`, :func:`check_npz_sizes`),
  :mod:`~gegs.io.text` (``.xyzrgb``/``.txt``), :mod:`~gegs.io.torch_files` (``.pth``, the safe unpickler):
  one reader per format, each returning raw arrays.
- :mod:`~gegs.io.read`: :func:`read_cloud`, which dispatches on :data:`SUPPORTED_EXTENSIONS`.
- :mod:`~gegs.io.write`: :func:`write_ply`, :func:`write_cloud`.
- :mod:`~gegs.io.transform`: :func:`read_transform`.
- :mod:`~gegs.io.summary`: :func:`describe`.
"""

from __future__ import annotations

from gegs.io.arrays import COLOR_KEYS, POSITION_KEYS
from gegs.io.limits import (
    DEFAULT_MAX_ABS_COORD,
    DEFAULT_MAX_POINTS,
    DEFAULT_MIN_POINTS,
    HEADER_LIMIT,
    MAX_POINTS_ENV,
    check_coordinate_range,
    clip_token,
    max_points_limit,
)
from gegs.io.numpy_files import check_npz_sizes, read_npy_header
from gegs.io.read import SUPPORTED_EXTENSIONS, read_cloud
from gegs.io.summary import describe
from gegs.io.transform import read_transform
from gegs.io.write import write_cloud, write_ply

__all__ = [
    "COLOR_KEYS",
    "DEFAULT_MAX_ABS_COORD",
    "DEFAULT_MAX_POINTS",
    "DEFAULT_MIN_POINTS",
    "HEADER_LIMIT",
    "MAX_POINTS_ENV",
    "POSITION_KEYS",
    "SUPPORTED_EXTENSIONS",
    "check_coordinate_range",
    "check_npz_sizes",
    "clip_token",
    "describe",
    "max_points_limit",
    "read_npy_header",
    "read_cloud",
    "read_transform",
    "write_cloud",
    "write_ply",
]
