"""The labelling page's server: Starlette routes over a :class:`LabellingSession`, served by uvicorn.

Security, as Jupyter's server does it for a local notebook:

* every request carries a random token (query ``token``, header
  ``X-Workbench-Token`` or the cookie the page's response sets);
* a request whose ``Origin`` is not the page's own, or whose ``Host`` is not
  the server's address (DNS rebinding), is refused;
* request bodies are bounded; strokes are checked as strokes files are;
* frames are addressed by index, layers and static files by names from
  fixed lists: nothing a client sends becomes a path.

The HTTP interface is documented in ``docs/annotate-page.md``.
"""

from __future__ import annotations

import contextlib
import hmac
import ipaddress
import secrets
import socket
from collections.abc import Callable
from importlib import resources
from typing import Any

import uvicorn
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route
from starlette.types import ASGIApp, Receive, Scope, Send

from workbench.annotating.labelling import LabellingError, LabellingSession, StaleWriteError, _item
from workbench.errors import WorkbenchError
from workbench.store.annotations import AnnotationConflictError
from workbench.store.files import JsonInputError, parse_json
from workbench.store.limits import LimitExceededError
from workbench.store.strokes import StrokesError, check_point_count, check_strokes_fit, parse_strokes

#: Largest request body, bytes: a stroke list of the points limit fits with room.
MAX_BODY_BYTES = 1 << 20
TOKEN_HEADER = "x-workbench-token"
STATIC_FILES = {"app.js": "text/javascript; charset=utf-8", "app.css": "text/css; charset=utf-8"}
_NO_CACHE = {"Cache-Control": "no-store"}
_CACHED = {"Cache-Control": "private, max-age=3600"}  # URLs carry a version: their content never changes


class ServerError(WorkbenchError):
    """The page's server cannot start as asked."""

    exit_code = 1


def _static(name: str) -> bytes:
    return resources.files("workbench.annotating").joinpath("static", name).read_bytes()


# --------------------------------------------------------------------------
# Guards: host, origin, token, body size
# --------------------------------------------------------------------------


class _Guard:
    """ASGI middleware refusing what is not the page's own, before any route runs."""

    def __init__(self, app: ASGIApp, *, token: str, authorities: set[str] | None, cookie: str) -> None:
        self.app, self.token, self.authorities, self.cookie = app, token, authorities, cookie

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        request = Request(scope)
        refusal = self._refusal(request)
        if refusal is not None:
            return await refusal(scope, receive, send)
        await self.app(scope, _bounded(receive), send)

    def _refusal(self, request: Request) -> Response | None:
        host = request.headers.get("host", "")
        if self.authorities is not None and host not in self.authorities:
            return _error(403, "origin", f"Host {host!r} is not this server's address")
        origin = request.headers.get("origin")
        if origin is not None and origin != f"http://{host}":
            return _error(403, "origin", f"requests from {origin!r} are refused; only the page itself may ask")
        given = (request.query_params.get("token") or request.headers.get(TOKEN_HEADER)
                 or request.cookies.get(self.cookie) or "")
        if not hmac.compare_digest(given.encode(), self.token.encode()):
            return _error(403, "auth", "a valid token is required: open the URL workbench annotate printed")
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            return _error(413, "too_large", f"a request body is at most {MAX_BODY_BYTES} bytes; got {length}")
        return None


class _BodyTooLarge(Exception):
    pass


def _bounded(receive: Receive) -> Receive:
    """`receive` that stops a body (chunked, without Content-Length) beyond MAX_BODY_BYTES."""
    seen = 0

    async def wrapped() -> dict:
        nonlocal seen
        message = await receive()
        if message["type"] == "http.request":
            seen += len(message.get("body", b""))
            if seen > MAX_BODY_BYTES:
                raise _BodyTooLarge()
        return message

    return wrapped


def _error(status: int, kind: str, message: str, **extra: Any) -> JSONResponse:
    return JSONResponse({"error": message, "kind": kind, **extra}, status_code=status, headers=_NO_CACHE)


# --------------------------------------------------------------------------
# Routes
# --------------------------------------------------------------------------


def create_app(labelling: LabellingSession, *, token: str, host: str, port: int) -> ASGIApp:
    """The page's ASGI app.

    Parameters
    ----------
    labelling : LabellingSession
    token : str
        The secret every request must carry.
    host, port : str, int
        Where the server listens. On a loopback address, the Host header must
        name it (``127.0.0.1:PORT``, ``localhost:PORT``): a page of another
        site that a DNS name was rebound for is refused. On any address, an
        Origin header must be the page's own.
    """
    cookie = f"workbench-token-{port}"
    authorities = authorities_of(host, port) if is_loopback(host) else None
    session_name = labelling.session_path.name
    shape = list(labelling.image_shape)

    async def page(request: Request) -> Response:
        response = Response(_static("index.html"), media_type="text/html; charset=utf-8", headers=_NO_CACHE)
        response.set_cookie(cookie, token, httponly=True, samesite="strict")
        return response

    async def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in STATIC_FILES:
            return _error(404, "not_found", f"no static file {name!r}")
        return Response(_static(name), media_type=STATIC_FILES[name], headers=_NO_CACHE)

    async def session(request: Request) -> Response:
        frames = await run_in_threadpool(labelling.frame_items)
        return _json({"session": str(session_name), "store": str(labelling.store.folder), "shape": shape,
                      "methods": [m.label for m in labelling.annotator.methods], "layers": labelling.layers,
                      "frames": frames})

    async def frames(request: Request) -> Response:
        return _json({"frames": await run_in_threadpool(labelling.frame_items)})

    async def frame(request: Request) -> Response:
        return _json(await run_in_threadpool(labelling.show, _index(request)))

    async def image(request: Request) -> Response:
        data = await run_in_threadpool(labelling.image_jpeg, _index(request))
        return Response(data, media_type="image/jpeg", headers=_CACHED)

    async def mask(request: Request) -> Response:
        outline = request.url.path.endswith("/outline")
        data = await run_in_threadpool(lambda: labelling.mask_png(_index(request), outline=outline))
        return Response(data, media_type="image/png", headers=_CACHED)

    async def layer(request: Request) -> Response:
        data = await run_in_threadpool(labelling.layer_png, _index(request), request.path_params["name"])
        return Response(data, media_type="image/png", headers=_CACHED)

    async def strokes(request: Request) -> Response:
        index, body = _index(request), await _body(request)
        records = _strokes(body, index, labelling)
        state = await run_in_threadpool(lambda: labelling.set_strokes(
            index, records, expected_version=_version(body), replace=_flag(body, "replace")))
        return _json(state)

    async def accept(request: Request) -> Response:
        index, body = _index(request), await _body(request)
        return _json(await run_in_threadpool(lambda: labelling.accept(index, expected_version=_version(body))))

    async def previous(request: Request) -> Response:
        index, body = _index(request), await _body(request)
        return _json(await run_in_threadpool(lambda: labelling.start_from_previous(
            index, expected_version=_version(body), replace=_flag(body, "replace"))))

    routes = [
        Route("/", page), Route("/static/{name}", static),
        Route("/api/session", session), Route("/api/frames", frames),
        Route("/api/frames/{index:int}", frame), Route("/api/frames/{index:int}/image", image),
        Route("/api/frames/{index:int}/mask", mask), Route("/api/frames/{index:int}/outline", mask),
        Route("/api/frames/{index:int}/layers/{name}", layer),
        Route("/api/frames/{index:int}/strokes", strokes, methods=["POST"]),
        Route("/api/frames/{index:int}/accept", accept, methods=["POST"]),
        Route("/api/frames/{index:int}/previous", previous, methods=["POST"]),
    ]
    handler = _handler(labelling)
    # handled in the app (not Starlette's last-resort handler): an answer, and no traceback in the log
    app = Starlette(routes=routes, exception_handlers={WorkbenchError: handler, OSError: handler, _BodyTooLarge: handler})
    return _Guard(app, token=token, authorities=authorities, cookie=cookie)


def _handler(labelling: LabellingSession) -> Callable:
    async def handle(request: Request, error: Exception) -> Response:
        if isinstance(error, StaleWriteError):
            current = None if error.current is None else _item(
                error.current.index, labelling.times.get(error.current.index, 0), error.current)
            return _error(409, "stale", str(error), current=current)
        if isinstance(error, LabellingError):
            return _error(409 if error.kind in ("protected", "no_previous") else
                          404 if error.kind == "not_found" else 400, error.kind, str(error))
        if isinstance(error, (_BodyTooLarge, LimitExceededError)):
            return _error(413, "too_large", str(error) or f"a request body is at most {MAX_BODY_BYTES} bytes")
        if isinstance(error, (StrokesError, JsonInputError)):
            return _error(400, "bad_request", str(error))
        if isinstance(error, AnnotationConflictError):  # the store's protection rule, checked as it commits
            return _error(409, "protected", str(error))
        if isinstance(error, (WorkbenchError, OSError)):
            return _error(500, "server", str(error))
        raise error

    return handle


def _json(data: Any) -> Response:
    return JSONResponse(data, headers=_NO_CACHE)


def _index(request: Request) -> int:
    return int(request.path_params["index"])


async def _body(request: Request) -> dict:
    data = await request.body()
    body = parse_json(data or b"{}", source="the request body", expected="a JSON object")
    if not isinstance(body, dict):
        raise JsonInputError(f"the request body: expected a JSON object, got {type(body).__name__}")
    return body


def _version(body: dict) -> int | None:
    version = body.get("expected_version")
    if version is not None and (not isinstance(version, int) or isinstance(version, bool) or version < 1):
        raise JsonInputError(f"expected_version: a record version >= 1 or null; got {version!r}")
    return version


def _flag(body: dict, name: str) -> bool:
    value = body.get(name, False)
    if not isinstance(value, bool):
        raise JsonInputError(f"{name}: true or false; got {value!r}")
    return value


def _strokes(body: dict, index: int, labelling: LabellingSession) -> list:
    """The body's strokes of frame `index`, checked as a strokes file's are."""
    items = body.get("strokes")
    if not isinstance(items, list):
        raise JsonInputError('strokes: a list like [{"label": "free", "points_xy": [[x, y]], "radius_px": 6}]')
    check_point_count(sum(len(s.get("points_xy", ())) for s in items if isinstance(s, dict)
                          and isinstance(s.get("points_xy"), list)), "the page's strokes")
    document = [{**s, "frame": index} if isinstance(s, dict) else s for s in items]
    records = parse_strokes(document, where="the page's strokes")
    check_strokes_fit(records, frames=labelling.times, shape=labelling.image_shape)
    return records


# --------------------------------------------------------------------------
# Serving
# --------------------------------------------------------------------------


def new_token() -> str:
    return secrets.token_urlsafe(24)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def bind(host: str, port: int) -> socket.socket:
    """A listening socket on `host`:`port` (0: a free port)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as error:
        raise ServerError(f"--host {host!r}: not an address of this machine ({error.strerror})") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as error:
        sock.close()
        raise ServerError(f"--port {port}: cannot listen on {host}:{port} ({error.strerror}); "
                          "choose another port, or leave --port out for a free one") from None
    sock.listen(64)
    sock.set_inheritable(True)
    return sock


def url_host(host: str) -> str:
    """`host` as a URL names it; a wildcard address as the loopback one."""
    if host in ("0.0.0.0", ""):
        return "127.0.0.1"
    if host == "::":
        return "[::1]"
    return f"[{host}]" if ":" in host else host


def authorities_of(host: str, port: int) -> set[str]:
    """The ``host:port`` forms a browser may use for the server."""
    names = {host} | ({"127.0.0.1", "localhost", "[::1]"} if is_loopback(host) else set())
    if ":" in host and not host.startswith("["):
        names = (names - {host}) | {f"[{host}]"}
    return {f"{name}:{port}" for name in names}


class _Server(uvicorn.Server):
    """uvicorn's server, stopping on Ctrl-C or SIGTERM without re-raising the signal: the report is written after."""

    @contextlib.contextmanager
    def capture_signals(self):
        with super().capture_signals():
            yield
            self._captured_signals.clear()


def serve(app: ASGIApp, sock: socket.socket) -> None:
    """Serve `app` on `sock` until Ctrl-C or SIGTERM."""
    config = uvicorn.Config(app, log_level="warning", lifespan="off", access_log=False,
                            timeout_graceful_shutdown=5)
    _Server(config).run(sockets=[sock])
