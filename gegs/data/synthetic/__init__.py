"""Procedural colored indoor scans: the app's built-in demo pair and training data for the learned model.

One job a module: ``config`` (seeds, SynthConfig, Intrinsics), ``textures`` (procedural noise and
textures), ``scene`` (the room and its furniture), ``scan`` (one RGB-D scan by ray casting),
``camera_paths`` (where the two cameras go), ``pairs`` (a pair at a requested overlap; the demo pair;
the flat wall). This package re-exports their public names.

A scene is a box room (floor, four walls, optional ceiling) with furniture (cabinets, shelves with
books, tables, crates, cylinders), every part an Open3D triangle mesh in one
``open3d.t.geometry.RaycastingScene``. Each object carries a procedural texture that is evaluated
at the 3D hit point (vectorized numpy): tiles/checkerboards, wooden planks, wood rings, stripes,
smooth gradients, random color patches (Voronoi cells) and framed posters, times a fine "grain"
and a view-independent diffuse lighting term from a few point lights. Floors and walls are large
flat, geometrically featureless areas on which only color tells places apart.

A scan is what an RGB-D camera sees: a pinhole camera (OpenCV convention: x right, y down, z
forward) casts one ray per pixel; hits with ``min_depth < z < max_depth`` are kept, depth gets
Kinect-like Gaussian noise ``sigma(z) = depth_noise + depth_noise_quad * z**2``, colors get
Gaussian noise, the points are back-projected into the camera's own frame and voxel-downsampled
with :func:`gegs.geometry.neighbors.voxel_downsample`.

A pair is two scans of one scene. Camera 1 is placed looking into the room; camera 2 is camera 1
moved along a seeded path ``P2(s)`` (yaw about the vertical, sideways/forward translation, a
little pitch and roll, all proportional to ``s`` in [0, 1]). The overlap (3DMatch convention,
smaller side, :func:`gegs.geometry.neighbors.overlap_ratio`) falls with ``s``; a bracketed
false-position search on ``s`` measures it on the very clouds that are returned (the noise
streams are fixed per pixel, so a re-scan at the same ``s`` is bit-identical), which is how the
requested overlap is hit to about +-1 point. When a path cannot reach the request, a few re-seeded
paths are tried before a :class:`~gegs.errors.ConfigError` is raised. The target (second) scan
gets an exposure change: per-channel gain in about [0.8, 1.25] and a small offset, clipped to
[0, 1].

Determinism: everything derives from ``np.random.SeedSequence(seed)`` through spawned sub-streams
(no global RNG), the ray caster and voxel grid are deterministic, so the same seed and config give
bit-identical arrays.

Seeds ``>= EVAL_SEED_START`` (9000) are reserved for evaluation: generators of training data must
skip them (use :func:`training_seeds` or check :func:`is_eval_seed`).
"""

from gegs.data.synthetic.camera_paths import look_at_cam_to_world
from gegs.data.synthetic.config import (
           DEMO_OVERLAP,
           DEMO_SEED,
           EVAL_SEED_START,
           Intrinsics,
           SynthConfig,
           is_eval_seed,
           training_seeds,
)
from gegs.data.synthetic.pairs import demo_pair, flat_wall_pair, make_pair
from gegs.data.synthetic.scan import scan
from gegs.data.synthetic.scene import Scene, SceneObject, make_scene
from gegs.data.synthetic.textures import Texture, fbm, value_noise
from gegs.data.synthetic.training import SELECTION_SEEDS, seed_split, sensor_config, training_pair

__all__ = ["DEMO_OVERLAP", "DEMO_SEED", "EVAL_SEED_START", "Intrinsics", "SELECTION_SEEDS", "Scene", "SceneObject", "SynthConfig", "Texture",
           "demo_pair", "fbm", "flat_wall_pair", "is_eval_seed", "look_at_cam_to_world", "make_pair", "make_scene", "scan",
           "seed_split", "sensor_config", "training_pair", "training_seeds", "value_noise"]
