"""Old import path of the scene relay, kept as a thin re-export: the viser client page
(``/api/jobs/{id}/scene/view``) and the WebSocket relay (``/api/jobs/{id}/scene/ws``) live in
:mod:`app.routes.scene` with the other scene routes."""

from app.routes.scene import MAX_MESSAGE, scene_view, scene_ws, viser_client_html  # noqa: F401
