"""What every request to the debugger passes before a route sees it (one ASGI middleware, outermost).

The server binds loopback by default, but every browser on the machine is a client too: a web page
from anywhere can make the browser send requests to ``127.0.0.1``. So, in order:

1. **Host** (DNS rebinding: a hostile name that resolves to 127.0.0.1 makes the API same-origin to that
   page). Without a token, the ``Host`` header must name this machine's loopback (``localhost``,
   ``127.0.0.1``, ``[::1]``), the bind address, or a name given with ``--allow-host``. With a token any
   name is accepted: the token is what protects a server bound to a shared network.
2. **Origin** on every state-changing request (anything but GET/HEAD/OPTIONS) and on WebSockets (the
   scene relay): a browser sends ``Origin`` there, and it must be this server's own origin (``http://`` +
   the Host). A cross-site form upload, a body-less cross-site POST or a foreign page's WebSocket is
   refused. Clients that send no ``Origin`` (curl, httpx, the CLI) are not browsers and pass.
3. **Token** (``--token`` / ``GEGS_TOKEN``; ``gegs-app`` makes one up when it binds a non-loopback
   address without one and prints the URL that carries it): a cookie set by the first visit to
   ``/?token=...``, an ``Authorization: Bearer`` header or a ``token`` query parameter. ``/api/health``
   stays open (it says nothing but "ok").
4. **Body size**: ``POST /api/pairs`` up to the upload cap, every other request up to ``max_body``
   bytes, counted as they arrive (``Content-Length`` first, then the actual bytes of a chunked body).

Every refusal is the API's JSON one-liner ``{"error": ...}``.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
from http.cookies import SimpleCookie
from urllib.parse import parse_qsl, urlencode

from gegs.errors import clip_token

TOKEN_COOKIE = "gegs_token"
LOOPBACK_HOSTS = frozenset({"localhost", "127.0.0.1", "::1"})
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
DEFAULT_MAX_BODY = 1 << 20  # JSON bodies (job configs, scene steps) are a few KB
OPEN_PATHS = frozenset({"/api/health"})


def is_loopback(host: str) -> bool:
    """``localhost`` or a loopback IP literal (127.0.0.0/8, ::1); never a name that merely starts so."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_name(value: str) -> str:
    """``Host`` header value without its port, lower-case; IPv6 brackets removed."""
    v = value.strip().lower()
    if v.startswith("["):
        return v[1:v.find("]")] if "]" in v else v
    return v.rsplit(":", 1)[0] if v.count(":") == 1 else v


async def send_json(send, status: int, message: str, headers: list[tuple[bytes, bytes]] | None = None) -> None:
    body = json.dumps({"error": message}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close"), *(headers or [])]})
    await send({"type": "http.response.body", "body": body})


class RequestGuard:
    """The checks of the module docstring. ``upload_bytes``: the cap for ``POST upload_path``;
    ``max_body``: for everything else. ``token``: None for none. ``allowed_hosts``: extra Host names."""

    def __init__(self, app, *, upload_bytes: int, upload_path: str = "/api/pairs", max_body: int = DEFAULT_MAX_BODY,
                 token: str | None = None, allowed_hosts: tuple[str, ...] = (), bind_host: str = "127.0.0.1") -> None:
        self.app = app
        self.upload_bytes = int(upload_bytes)
        self.upload_path = upload_path
        self.max_body = int(max_body)
        self.token = token or None
        self.hosts = set(LOOPBACK_HOSTS) | {h.strip().lower() for h in allowed_hosts if h.strip()}
        if bind_host and bind_host not in ("0.0.0.0", "::", ""):
            self.hosts.add(bind_host.lower())

    # -- checks -----------------------------------------------------------------------------------
    def _host_ok(self, host: str) -> bool:
        return self.token is not None or host_name(host) in self.hosts or is_loopback(host_name(host))

    def _origin_ok(self, origin: str | None, host: str, sec_fetch_site: str | None) -> bool:
        if sec_fetch_site == "cross-site":
            return False
        if origin is None:
            return True  # not a browser
        return origin.lower() in (f"http://{host.lower()}", f"https://{host.lower()}")

    def _token_of(self, headers: dict[bytes, bytes], query: str) -> str | None:
        auth = headers.get(b"authorization", b"").decode("latin-1")
        if auth.lower().startswith("bearer "):
            return auth[7:].strip()
        q = dict(parse_qsl(query, keep_blank_values=True))
        if "token" in q:
            return q["token"]
        cookie = headers.get(b"cookie")
        if cookie:
            try:
                c = SimpleCookie(cookie.decode("latin-1"))
            except Exception:
                return None
            if TOKEN_COOKIE in c:
                return c[TOKEN_COOKIE].value
        return None

    def _token_ok(self, given: str | None) -> bool:
        return self.token is None or (given is not None and hmac.compare_digest(given.encode(), self.token.encode()))

    # -- ASGI -------------------------------------------------------------------------------------
    async def __call__(self, scope, receive, send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers: dict[bytes, bytes] = {}
        for k, v in scope.get("headers", []):
            headers.setdefault(k, v)
        host = headers.get(b"host", b"").decode("latin-1")
        origin = headers[b"origin"].decode("latin-1") if b"origin" in headers else None
        fetch_site = headers[b"sec-fetch-site"].decode("latin-1") if b"sec-fetch-site" in headers else None
        method = scope.get("method", "GET")
        path = scope.get("path", "")
        query = scope.get("query_string", b"").decode("latin-1")

        problem = None
        if not self._host_ok(host):
            problem = (400, f"request refused: Host {clip_token(repr(host), 100)} is not this server (a DNS-rebinding guard); "
                            "start gegs-app with --allow-host NAME to serve that name")
        elif (kind == "websocket" or method not in SAFE_METHODS) and not self._origin_ok(origin, host, fetch_site):
            problem = (403, f"request refused: a cross-origin {'WebSocket' if kind == 'websocket' else method} "
                            f"from {clip_token(repr(origin or fetch_site or '?'), 100)}")
        elif path not in OPEN_PATHS and not self._token_ok(self._token_of(headers, query)):
            problem = (401, "this server needs its access token: open the URL gegs-app printed "
                            "(.../?token=...) or send 'Authorization: Bearer <token>'")
        if problem is not None:
            if kind == "websocket":
                await send({"type": "websocket.close", "code": 1008, "reason": problem[1][:120]})
            else:
                await send_json(send, *problem)
            return
        if kind == "websocket":
            await self.app(scope, receive, send)
            return
        if self.token is not None and method == "GET" and "token=" in query and not path.startswith("/api/"):
            await self._set_cookie_and_redirect(scope, send, query)
            return
        await self._capped(scope, receive, send, headers)

    async def _set_cookie_and_redirect(self, scope, send, query: str) -> None:
        """The first visit's ``/?token=...``: keep it as a cookie, and drop it from the address bar."""
        rest = urlencode([(k, v) for k, v in parse_qsl(query, keep_blank_values=True) if k != "token"])
        location = scope.get("path", "/") + (f"?{rest}" if rest else "")
        cookie = f"{TOKEN_COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict"
        await send({"type": "http.response.start", "status": 303,
                    "headers": [(b"location", location.encode()), (b"set-cookie", cookie.encode()),
                                (b"content-length", b"0")]})
        await send({"type": "http.response.body", "body": b""})

    async def _capped(self, scope, receive, send, headers: dict[bytes, bytes]) -> None:
        is_upload = scope.get("method") == "POST" and scope.get("path", "").rstrip("/") == self.upload_path
        cap = self.upload_bytes if is_upload else self.max_body
        what = "upload" if is_upload else "request body"
        message = f"{what} too large: the limit is {cap / (1 << 20):g} MB" if cap >= (1 << 20) else \
            f"{what} too large: the limit is {cap} bytes"
        length = headers.get(b"content-length")
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                n = -1
            if n > cap:
                await send_json(send, 413, message)
                return
        state = {"count": 0, "exceeded": False, "sent": False}

        async def counting_receive():
            msg = await receive()
            if msg["type"] == "http.request":
                state["count"] += len(msg.get("body", b""))
                if state["count"] > cap:
                    state["exceeded"] = True
                    return {"type": "http.disconnect"}  # stop the body parser here
            return msg

        async def guarded_send(msg):
            if state["exceeded"]:
                if not state["sent"]:
                    state["sent"] = True
                    await send_json(send, 413, message)
                return
            await send(msg)

        try:
            await self.app(scope, counting_receive, guarded_send)
        except Exception:
            if not state["exceeded"]:
                raise
        if state["exceeded"] and not state["sent"]:
            state["sent"] = True
            await send_json(send, 413, message)
