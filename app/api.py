"""Old import path of the ``/api`` routes' helpers, kept as a thin re-export: the routes live in
:mod:`app.routes` (server, pairs, jobs, events, scene), included by ``app.main.create_app``."""

from app.routes.common import END_EVENTS, error, existing_job  # noqa: F401
from app.routes.events import MAX_STREAMS  # noqa: F401
from app.routes.jobs import APP_DEFAULTS, JobIn, with_app_defaults  # noqa: F401
from app.routes.pairs import UPLOAD_EXTENSIONS  # noqa: F401
from app.routes.scene import ColorsIn, StepIn  # noqa: F401
