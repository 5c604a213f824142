"""Old import path of the job scenes, kept as a thin re-export: the code lives in :mod:`app.scene`
(history, residual, layers, panels, job_scene, manager)."""

from app.scene import (  # noqa: F401
    COLOR_KEYS,
    COLOR_MODES,
    DIFF_GAIN,
    FLAT,
    GHOST,
    LAYERS,
    MATCH_FILTERS,
    MAX_POINTS,
    RESIDUAL_BINS_CM,
    TOP_K,
    TOP_N,
    JobScene,
    SceneManager,
    Step,
    render_pane,
)
