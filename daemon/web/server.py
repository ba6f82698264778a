"""The web interface's HTTP API, served by the daemon itself (aiohttp, in its own thread).

``focusd run --http HOST:PORT`` (or ``[http] listen``) starts :class:`HttpServer`: an asyncio
event loop in a thread of its own, so requests never block the capture loop or the watchdog.
Compositing runs in a bounded thread pool (``http.render_threads``); each job being edited keeps
its stack prepared in RAM (:mod:`focusd.daemon.web.editor`). Routes (all JSON unless noted)::

    GET  /                                   the page (?token=... stores the token as a cookie)
    GET  /static/{app.js,style.css}          the page's code
    POST /api/login                          {"token": "..."} -> cookie
    GET  /api/status                         the daemon's status
    POST /api/capture | /api/cancel          trigger a capture (202; 409 busy) | cancel the sweep
    GET  /api/jobs                           finished and active jobs (editable or not)
    GET  /api/jobs/{job}                     one job (its job.json when finished)
    GET  /api/jobs/{job}/files/{name}[?w=N]  a file of the job folder (N: downscaled JPEG)
    POST /api/jobs/{job}/session             prepare the job for editing -> size, optics
    GET  /api/jobs/{job}/depth?x=&y=         depth (dpt) under a full-resolution pixel
    POST /api/jobs/{job}/render              an edit (editor.RenderRequest) -> render summary
    GET  /api/jobs/{job}/renders/{r}.jpg|png the render's image (?download=1 for a file name)
    GET  /api/jobs/{job}/renders/{r}/defocus.png | markup.png   |C*| and D in the paper's colours
    GET  /api/jobs/{job}/maps/depth.png      the depth map (black = near, white = far)
    GET  /api/events                         server-sent events: status, session, render

Safety: bound to loopback unless configured; on any other address every ``/api`` request needs
the token (``Authorization: Bearer``, or the ``focusd_token`` cookie the page sets), generated at
first start with :mod:`secrets` into ``http.token_file`` (mode 0600). POSTs must be JSON and not
cross-origin; without a token the Host header must name this machine (DNS rebinding). Bodies,
strokes, pending renders, edit sessions and event streams are bounded; job ids and file names
are validated (no path traversal). Every error is ``{"ok": false, "error": "..."}``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import ipaddress
import json
import logging
import os
import re
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from focusd.daemon.backend import Busy, NotEditable
from focusd.daemon.config import ConfigError, parse_listen
from focusd.daemon.outputs import JOB_ID_RE, OutputError
from focusd.daemon.web.editor import EditError, EditorPool, RenderRequest, encode_rgb
from focusd.pipeline.errors import FocusdError, StackError, worded
from focusd.pipeline.io import loads_json

log = logging.getLogger("focusd.http")

WEB_DIR = Path(__file__).resolve().parent  # the page lives beside this module
STATIC_FILES = {"app.js": "text/javascript", "style.css": "text/css"}
COOKIE = "focusd_token"
FILE_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
FILE_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png",
              ".tif": "image/tiff", ".tiff": "image/tiff", ".exr": "image/x-exr",
              ".json": "application/json"}
PREVIEWABLE = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
PREFETCH_DELAY_S = 0.2  # after a preview with strokes, before spreading them at full size
#: What a client knows each pipeline parameter as: a pipeline error names its parameters
#: (``FocusdError.parameters``), and error replies show them as the render request's JSON
#: fields, or as the stack's own stack.json entries for optics no request can supply.
PARAMETER_FIELDS: dict[str, str] = {
    "f_number_virtual": "f_number",
    "k": "k",
    "focus_dpt": "focus_dpt",
    "focus_index": "focus",
    "defocus_px": "strokes",
    "defocus_mm": "strokes",
    "focal_length_mm": "stack.json camera.focal_length_mm",
    "f_number": "stack.json camera.f_number",
    "pixel_pitch_mm": "stack.json camera.pixel_pitch_mm",
    "lens_positions_dpt": "stack.json frames[].lens_position_dpt",
}


class HttpError(FocusdError, OSError):
    """The web interface could not start (address in use, bad token file)."""


# -- token ------------------------------------------------------------------------------------

def load_or_create_token(path: str | os.PathLike) -> str:
    """The access token in ``path``; created (random, mode 0600) when missing."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return _read_token(p)
    except OSError as exc:
        raise ConfigError(f"http.token_file = {str(p)!r}: cannot create it "
                        f"({exc.strerror or exc}); choose another path") from exc
    token = secrets.token_urlsafe(24)
    with os.fdopen(fd, "w") as fh:
        fh.write(token + "\n")
        fh.flush()
        os.fsync(fh.fileno())
    return token


def _read_token(p: Path) -> str:
    try:
        if p.stat().st_mode & 0o077:
            os.chmod(p, 0o600)  # a copied file must not stay readable by others
        token = p.read_text().strip()
    except OSError as exc:
        raise ConfigError(f"http.token_file = {str(p)!r}: unreadable ({exc.strerror or exc}); "
                        "fix its permissions or delete it to make a new token") from exc
    if len(token) < 16:
        raise ConfigError(f"http.token_file = {str(p)!r}: the token is shorter than 16 "
                        "characters; delete the file to make a new one")
    return token


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# -- events --------------------------------------------------------------------------------

class EventHub:
    """Fan-out of progress events to the connected ``/api/events`` streams.

    :meth:`publish` may be called from any thread; each stream has a bounded queue that drops
    its oldest events when the client reads too slowly.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, max_clients: int):
        self.loop = loop
        self.max_clients = max_clients
        self._queues: set[asyncio.Queue] = set()
        self.closed = False

    def publish(self, kind: str, data: dict[str, Any]) -> None:
        if self.closed:
            return
        try:
            self.loop.call_soon_threadsafe(self._fanout, kind, data)
        except RuntimeError:  # loop closed during shutdown
            pass

    def _fanout(self, kind: str, data: Any) -> None:
        for q in list(self._queues):
            if q.full():
                q.get_nowait()
            q.put_nowait((kind, data))

    def has_clients(self) -> bool:
        return bool(self._queues)

    def subscribe(self) -> asyncio.Queue:
        if len(self._queues) >= self.max_clients:
            raise _Refused(503, f"too many event streams ({self.max_clients}, "
                                "http.max_event_clients); close another tab")
        q: asyncio.Queue = asyncio.Queue(maxsize=256)
        self._queues.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        self._queues.discard(q)

    def close(self) -> None:
        self.closed = True
        self._fanout("close", None)


class _Refused(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


# -- the application ---------------------------------------------------------------------------

class WebApp:
    """The aiohttp application over ``backend`` (a :class:`~focusd.daemon.backend.Backend`):
    the state the handlers share, and one method per route (:meth:`build` lists them).

    ``token`` None serves without authentication (loopback only). Must be made with the event
    loop that will serve it running or set (the event hub binds to it).
    """

    def __init__(self, backend, http_config, *, token: str | None,
                 bound_host: str = "127.0.0.1",
                 executor: concurrent.futures.Executor | None = None,
                 session_options: dict[str, Any] | None = None):
        from aiohttp import web

        self.web = web
        self.backend = backend
        self.cfg = http_config
        self.token = token
        self.loop = asyncio.get_event_loop()
        self.hub = EventHub(self.loop, self.cfg.max_event_clients)
        self.own_executor = executor is None
        self.executor = executor or concurrent.futures.ThreadPoolExecutor(
            max_workers=self.cfg.render_threads, thread_name_prefix="http-render")
        self.pool = EditorPool(backend.load_stack, max_sessions=self.cfg.max_sessions,
                               session_options=session_options or {}, progress=self.hub.publish)
        self.pending = 0  # renders waiting for or running in the executor
        self.previews: OrderedDict[tuple, bytes] = OrderedDict()
        self.allowed_hosts = {"127.0.0.1", "localhost", "::1", bound_host.lower()}
        self.latest_preview: dict[str, int] = {}  # job -> the sequence number of its newest edit
        self.background: list[asyncio.Future] = []

    def fail(self, status: int, message: str):
        return self.web.json_response({"ok": False, "error": message}, status=status)

    async def offload(self, fn: Callable, *args):
        """Run blocking work in the pool; refuse when too much is already waiting."""
        if self.pending >= self.cfg.max_pending_renders:
            raise _Refused(503, f"{self.pending} renders are already waiting "
                                f"(http.max_pending_renders); try again shortly")
        self.pending += 1
        try:
            return await self.loop.run_in_executor(self.executor, fn, *args)
        finally:
            self.pending -= 1

    def authorised(self, request) -> bool:
        if self.token is None:
            return True
        header = request.headers.get("Authorization", "")
        given = header[7:].strip() if header.startswith("Bearer ") else \
            request.cookies.get(COOKIE, "")
        return bool(given) and secrets.compare_digest(given.encode(), self.token.encode())

    async def guard(self, request, handler):
        try:
            path = request.path
            if self.token is None:
                host = (request.url.host or "").lower().strip("[]")
                if host not in self.allowed_hosts:
                    return self.fail(403, f"unexpected Host {host!r}: without a token only this "
                                     "machine's addresses are served")
            if request.method not in ("GET", "HEAD"):
                origin = request.headers.get("Origin")
                if origin and urlsplit(origin).netloc != request.host:
                    return self.fail(403, f"cross-origin request from {origin} refused")
                if request.content_type != "application/json" and (
                        request.method != "DELETE" or request.can_read_body):
                    return self.fail(415, f"{request.method} bodies must be JSON (Content-Type: "
                                     "application/json)")
                if request.content_length is not None and \
                        request.content_length > self.cfg.max_body_bytes:
                    return self.fail(413, f"request body of {request.content_length} bytes exceeds "
                                     f"{self.cfg.max_body_bytes} (http.max_body_bytes)")
            if path.startswith("/api/") and path != "/api/login" and not self.authorised(request):
                return self.fail(401, "missing or wrong token: open the link `focusd status` "
                                      "shows, or send Authorization: Bearer <token>")
            return await handler(request)
        except self.web.HTTPException as exc:
            if exc.status < 400:
                raise
            return self.fail(exc.status, exc.reason if exc.text is None or exc.text.startswith(
                str(exc.status)) else exc.text)
        except _Refused as exc:
            return self.fail(exc.status, str(exc))
        except NotEditable as exc:
            return self.fail(409, str(exc))
        except (EditError, StackError) as exc:
            return self.fail(400, worded(exc, PARAMETER_FIELDS))
        except OutputError as exc:
            return self.fail(404 if "no such job" in str(exc) else 400, str(exc))
        except FocusdError as exc:
            if isinstance(exc, Busy):
                return self.fail(409, str(exc))
            log.warning("%s %s: %s", request.method, request.path, exc)
            return self.fail(500, f"{type(exc).__name__}: {worded(exc, PARAMETER_FIELDS)}")
        except (ConnectionResetError, asyncio.CancelledError):
            raise
        except Exception as exc:  # noqa: BLE001 - a bug must not take the server down
            log.exception("%s %s failed", request.method, request.path)
            return self.fail(500, f"internal error ({type(exc).__name__}); see the daemon's log")

    # aiohttp's mark of a new-style middleware (what ``web.middleware`` sets); a bound method
    # reads it from its function.
    guard.__middleware_version__ = 1

    async def body_json(self, request) -> Any:
        try:
            return loads_json(await request.text())
        except ValueError as exc:
            raise EditError(f"the body is not valid JSON ({exc})") from None

    def job_id_of(self, request) -> str:
        job = request.match_info["job"]
        if not JOB_ID_RE.match(job):
            raise EditError(f"not a job id: {job[:40]!r} (expected YYYYMMDD-HHMMSS-NNNN)")
        return job

    # -- page ----------------------------------------------------------------------------
    async def index(self, request):
        given = request.query.get("token")
        if given is not None and self.token is not None:
            if not secrets.compare_digest(given.encode(), self.token.encode()):
                return self.fail(401, "wrong token in the link; copy it again from `focusd status`")
            resp = self.web.Response(status=303, headers={"Location": "/"})
            resp.set_cookie(COOKIE, self.token, httponly=True, samesite="Strict",
                            max_age=365 * 86400)
            return resp
        return self.web.FileResponse(WEB_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    async def static(self, request):
        name = request.match_info["name"]
        if name not in STATIC_FILES:
            return self.fail(404, f"no static file {name[:40]!r}")
        return self.web.FileResponse(WEB_DIR / name, headers={"Cache-Control": "no-cache",
                                                         "Content-Type": STATIC_FILES[name]})

    async def login(self, request):
        body = await self.body_json(request)
        given = body.get("token") if isinstance(body, dict) else None
        if self.token is None:
            return self.web.json_response({"ok": True, "token_required": False})
        if not isinstance(given, str) or not secrets.compare_digest(given.encode(),
                                                                    self.token.encode()):
            return self.fail(401, "wrong token; `focusd status` shows it")
        resp = self.web.json_response({"ok": True, "token_required": True})
        resp.set_cookie(COOKIE, self.token, httponly=True, samesite="Strict", max_age=365 * 86400)
        return resp

    # -- daemon --------------------------------------------------------------------------
    async def status(self, request):
        doc = self.backend.status()
        return self.web.json_response({**doc, "editing": self.pool.jobs(),
                                  "token_required": self.token is not None}, dumps=_dumps)

    async def capture(self, request):
        return self.web.json_response({"ok": True, **self.backend.capture()}, status=202,
                                      dumps=_dumps)

    async def cancel(self, request):
        return self.web.json_response(self.backend.cancel(), dumps=_dumps)

    async def jobs(self, request):
        return self.web.json_response({"ok": True, **self.backend.list_jobs()}, dumps=_dumps)

    async def job(self, request):
        return self.web.json_response(self.backend.job(self.job_id_of(request)), dumps=_dumps)

    async def job_file(self, request):
        job = self.job_id_of(request)
        name = request.match_info["name"]
        ext = os.path.splitext(name)[1].lower()
        if not FILE_NAME_RE.match(name) or ext not in FILE_TYPES:
            raise EditError(f"not a servable file name: {name[:40]!r} (images and JSON of the "
                            "job folder only)")
        folder = self.backend.job_dir(job)
        path = (folder / name).resolve()
        if path.parent != folder.resolve() or not path.is_file():
            return self.fail(404, f"job {job} has no file {name}")
        width = request.query.get("w")
        if width is None:
            return self.web.FileResponse(path, headers={"Content-Type": FILE_TYPES[ext],
                                                   "Cache-Control": "max-age=3600"})
        if ext not in PREVIEWABLE or not width.isdigit() or not 16 <= int(width) <= 4096:
            raise EditError("w must be a width of 16..4096 pixels, for jpg, png or tif files")
        key = (job, name, int(width))
        data = self.previews.get(key)
        if data is None:
            data = await self.offload(_downscaled_jpeg, path, int(width))
            self.previews[key] = data
            while len(self.previews) > 64:
                self.previews.popitem(last=False)
        return self.web.Response(body=data, content_type="image/jpeg",
                            headers={"Cache-Control": "max-age=3600"})

    # -- editing -------------------------------------------------------------------------
    async def open_session(self, request):
        job = self.job_id_of(request)
        if self.pool.cached(job) is None:
            self.backend.job(job)  # an unknown job is a 404, not "cannot be edited"
        if not self.backend.editable(job) and self.pool.cached(job) is None:
            raise NotEditable(f"job {job} cannot be edited: its stack is not in RAM and its "
                              "folder has no stack/ (outputs.save_stack = true keeps stacks)")
        session = await self.offload(self.pool.get, job)
        return self.web.json_response({"ok": True, **session.info()}, dumps=_dumps)

    async def session_of(self, request):
        job = self.job_id_of(request)
        session = self.pool.cached(job)
        if session is None:
            session = await self.offload(self.pool.get, job)
        return session

    async def depth(self, request):
        session = await self.session_of(request)
        try:
            x, y = float(request.query["x"]), float(request.query["y"])
        except (KeyError, ValueError):
            raise EditError("give x and y (full-resolution pixels), e.g. ?x=120&y=80") from None
        value = session.depth_at(x, y)
        return self.web.json_response({"ok": True, "x": x, "y": y, "depth": value,
                                  "units": session.full.units})

    async def render(self, request):
        job = self.job_id_of(request)
        body = await self.body_json(request)
        req = RenderRequest.from_json(body, max_strokes=self.cfg.max_strokes,
                                      max_points=self.cfg.max_points)
        t0 = time.perf_counter()
        session = await self.session_of(request)
        seq = self.latest_preview[job] = self.latest_preview.get(job, 0) + 1
        result = await self.offload(session.render, req)
        if req.quality == "preview" and req.strokes:
            self.loop.call_later(PREFETCH_DELAY_S, self.prefetch, session, job, seq, req)
        base = f"/api/jobs/{job}/renders/{result.id}"
        return self.web.json_response({
            "ok": True, **result.summary(), "job": job, "image": f"{base}.jpg",
            "png": f"{base}.png", "defocus": f"{base}/defocus.png",
            "markup": f"{base}/markup.png" if result.markup is not None else None,
            "request_s": round(time.perf_counter() - t0, 4),
            "full_width": session.width, "full_height": session.height}, dumps=_dumps)

    def prefetch(self, session, job: str, seq: int, req: RenderRequest) -> None:
        # Spread the strokes at full size while the user looks at the preview, so "Render
        # final" only composites. Only for the newest edit of the job and when no render waits:
        # a burst of edits (dragging the slider, quick strokes) never queues behind it.
        if self.latest_preview.get(job) == seq and self.pending == 0 and not self.hub.closed:
            self.loop.run_in_executor(self.executor, session.prefetch_final_markup, req)

    async def render_image(self, request):
        job = self.job_id_of(request)
        session = self.pool.cached(job)
        result = session.render_by_id(request.match_info["render"]) if session else None
        if result is None:
            return self.fail(404, f"job {job} has no render {request.match_info['render'][:16]!r} "
                             "in RAM (only the last few are kept)")
        fmt = request.match_info["fmt"]
        kind = request.match_info.get("kind")
        if kind is None:
            data = await self.offload(result.encoded, "jpeg" if fmt == "jpg" else "png")
            ctype = "image/jpeg" if fmt == "jpg" else "image/png"
            name = f"focusd-{job}-{result.id}-{result.quality}.{fmt}"
        else:
            data = await self.offload(_map_png, result, kind)
            ctype, name = "image/png", f"focusd-{job}-{result.id}-{kind}.png"
        headers = {"Cache-Control": "private, max-age=600"}
        if request.query.get("download"):
            headers["Content-Disposition"] = f'attachment; filename="{name}"'
        return self.web.Response(body=data, content_type=ctype, headers=headers)

    async def depth_map(self, request):
        session = await self.session_of(request)
        data = await self.offload(lambda: encode_rgb(session.depth_rgb(), "png"))
        return self.web.Response(body=data, content_type="image/png",
                            headers={"Cache-Control": "private, max-age=600"})

    # -- events --------------------------------------------------------------------------
    async def events(self, request):
        q = self.hub.subscribe()
        resp = self.web.StreamResponse(headers={"Content-Type": "text/event-stream",
                                           "Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
        try:
            await resp.prepare(request)
            await resp.write(_sse("status", self._status_doc()))
            while True:
                try:
                    kind, data = await asyncio.wait_for(q.get(), timeout=15.0)
                except TimeoutError:
                    await resp.write(b": keep-alive\n\n")
                    continue
                if kind == "close":
                    break
                await resp.write(_sse(kind, data))
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self.hub.unsubscribe(q)
        return resp

    def _status_doc(self) -> dict[str, Any]:
        doc = self.backend.status()
        return {k: doc.get(k) for k in ("state", "status_text", "camera", "current", "jobs",
                                        "recent", "queued", "counts")}

    async def poll_status(self, app_):
        last = None
        while True:
            if not self.hub.has_clients():  # nobody listening: do not poll the daemon
                last = None
                await asyncio.sleep(0.25)
                continue
            try:
                doc = self._status_doc()
                text = json.dumps(doc, sort_keys=True, default=str)
                if text != last:
                    last = text
                    self.hub._fanout("status", doc)
            except Exception:  # noqa: BLE001 - the poller must survive a bad moment
                log.debug("status poll failed", exc_info=True)
            await asyncio.sleep(0.25)

    async def start_background(self, app_):
        self.background.append(asyncio.ensure_future(self.poll_status(app_)))

    async def stop_background(self, app_):
        self.hub.close()
        for task in self.background:
            task.cancel()
        if self.own_executor:
            self.executor.shutdown(wait=False, cancel_futures=True)

    async def not_found(self, request):
        return self.fail(404, f"no such route: {request.method} {request.path[:80]}")

    def build(self):
        """The application with its middleware, background task and routes."""
        app = self.web.Application(middlewares=[self.guard],
                                   client_max_size=self.cfg.max_body_bytes)
        app.on_startup.append(self.start_background)
        app.on_shutdown.append(self.stop_background)
        routes = [
            ("GET", "/", self.index),
            ("GET", "/static/{name}", self.static),
            ("POST", "/api/login", self.login),
            ("GET", "/api/status", self.status),
            ("POST", "/api/capture", self.capture),
            ("POST", "/api/cancel", self.cancel),
            ("GET", "/api/jobs", self.jobs),
            ("GET", "/api/events", self.events),
            ("GET", "/api/jobs/{job}", self.job),
            ("GET", "/api/jobs/{job}/files/{name}", self.job_file),
            ("POST", "/api/jobs/{job}/session", self.open_session),
            ("GET", "/api/jobs/{job}/depth", self.depth),
            ("POST", "/api/jobs/{job}/render", self.render),
            ("GET", "/api/jobs/{job}/maps/depth.png", self.depth_map),
            ("GET", r"/api/jobs/{job}/renders/{render:r\d+}.{fmt:jpg|png}", self.render_image),
            ("GET", r"/api/jobs/{job}/renders/{render:r\d+}/{kind:defocus|markup}.{fmt:png}",
             self.render_image),
            ("*", "/{tail:.*}", self.not_found),
        ]
        for method, path, handler in routes:
            app.router.add_route(method, path, handler)
        return app


def create_app(backend, http_config, *, token: str | None, bound_host: str = "127.0.0.1",
               executor: concurrent.futures.Executor | None = None,
               session_options: dict[str, Any] | None = None):
    """The aiohttp application of a :class:`WebApp` over ``backend``."""
    return WebApp(backend, http_config, token=token, bound_host=bound_host, executor=executor,
                  session_options=session_options).build()


def _dumps(obj: Any) -> str:
    return json.dumps(obj, default=_json_default)


def _json_default(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def _sse(kind: str, data: Any) -> bytes:
    return f"event: {kind}\ndata: {_dumps(data)}\n\n".encode()


def _downscaled_jpeg(path: Path, width: int) -> bytes:
    import cv2

    from focusd.daemon.output_images import encode_for, value_scale
    from focusd.pipeline.io import read_image

    pixels, _meta = read_image(path)
    color = "linear" if pixels.dtype.kind == "f" else "srgb"
    rgb = encode_for("jpeg", pixels, color, value_scale(pixels.dtype))
    h, w = rgb.shape[:2]
    if w > width:
        rgb = cv2.resize(rgb, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    if rgb.ndim == 3 and rgb.shape[2] == 1:
        rgb = rgb[..., 0]
    return encode_rgb(rgb[..., :3] if rgb.ndim == 3 else rgb, "jpeg", jpeg_quality=85)


def _map_png(result, kind: str) -> bytes:
    from focusd.pipeline.defocus import defocus_to_rgb
    from focusd.pipeline.freeform import markup_to_rgb

    if kind == "defocus":
        return encode_rgb(defocus_to_rgb(result.defocus_px), "png")
    if result.markup is None:
        raise EditError(f"render {result.id} has no markup (no focus or defocus strokes)")
    return encode_rgb(markup_to_rgb(result.markup), "png")


# -- the server thread --------------------------------------------------------------------------

class _BadRequestLog(logging.Filter):
    """aiohttp logs a malformed request (a header over 8190 bytes, bad syntax) with a full
    traceback: make it one line, at most once per 10 s."""

    def __init__(self):
        super().__init__()
        self._last = 0.0
        self._suppressed = 0

    def filter(self, record: logging.LogRecord) -> bool:
        from aiohttp.http_exceptions import HttpProcessingError

        exc = record.exc_info[1] if record.exc_info else None
        if not isinstance(exc, HttpProcessingError):
            return True
        now = time.monotonic()
        if now - self._last < 10.0:
            self._suppressed += 1
            return False
        more = f" ({self._suppressed} more suppressed)" if self._suppressed else ""
        self._last, self._suppressed = now, 0
        message = " ".join(str(getattr(exc, "message", exc)).split())[:160]
        record.msg, record.args = f"http: refused a malformed request: {message}{more}", ()
        record.exc_info = record.exc_text = None
        record.levelno, record.levelname = logging.WARNING, "WARNING"
        return True


_BAD_REQUEST_LOG = _BadRequestLog()


class _ConnectionGuard:
    """Bounds what a client can hold without sending a request: at most ``max_connections``
    open connections (more are answered 503 and closed at once, so descriptors never run out),
    and ``header_timeout_s`` to send each request's headers (a half-open or trickling client is
    closed). The accept loop's errors are logged at most once per ``_LOG_EVERY_S``."""

    _LOG_EVERY_S = 10.0

    def __init__(self, loop, max_connections: int, header_timeout_s: float):
        self.loop = loop
        self.max_connections = int(max_connections)
        self.header_timeout_s = float(header_timeout_s)
        self.open: set = set()
        self._waiting: dict = {}  # handler -> timer until its next request's headers
        self._last_log = 0.0
        self._suppressed = 0

    def protocol(self, server):
        # counted when made: the loop may make a batch of protocols before any connects
        if len(self.open) >= self.max_connections:
            return _Refusal()
        guarded = _Guarded(server(), self)
        self.open.add(guarded.inner)
        return guarded

    def opened(self, handler, transport) -> None:
        self.arm(handler, transport)

    def closed(self, handler) -> None:
        self.open.discard(handler)
        timer = self._waiting.pop(handler, None)
        if timer is not None:
            timer.cancel()

    def arm(self, handler, transport) -> None:
        def expire():
            self._waiting.pop(handler, None)
            if not transport.is_closing():
                transport.close()

        old = self._waiting.pop(handler, None)
        if old is not None:
            old.cancel()
        self._waiting[handler] = self.loop.call_later(self.header_timeout_s, expire)

    @property
    def middleware(self):
        from aiohttp import web

        @web.middleware
        async def headers_arrived(request, handler):
            protocol = request.protocol
            timer = self._waiting.pop(protocol, None)
            if timer is not None:
                timer.cancel()
            try:
                return await handler(request)
            finally:
                transport = request.transport
                if transport is not None and protocol in self.open:
                    self.arm(protocol, transport)  # the next request's headers, on keep-alive

        return headers_arrived

    def exception_handler(self, loop, context) -> None:
        now = time.monotonic()
        if now - self._last_log < self._LOG_EVERY_S:
            self._suppressed += 1
            return
        more = f" ({self._suppressed} more like it suppressed)" if self._suppressed else ""
        self._last_log, self._suppressed = now, 0
        exc = context.get("exception")
        log.error("http: %s%s%s", context.get("message", "error"),
                  f": {exc}" if exc is not None else "", more)


class _Guarded(asyncio.Protocol):
    """aiohttp's request handler, with the guard told when it opens and closes."""

    def __init__(self, inner, guard: _ConnectionGuard):
        self.inner = inner
        self.guard = guard

    def connection_made(self, transport) -> None:
        self.inner.connection_made(transport)
        self.guard.opened(self.inner, transport)

    def data_received(self, data: bytes) -> None:
        self.inner.data_received(data)

    def eof_received(self):
        return self.inner.eof_received()

    def connection_lost(self, exc) -> None:
        self.guard.closed(self.inner)
        self.inner.connection_lost(exc)

    def pause_writing(self) -> None:
        self.inner.pause_writing()

    def resume_writing(self) -> None:
        self.inner.resume_writing()


class _Refusal(asyncio.Protocol):
    """A connection over the limit: one 503, then closed."""

    def connection_made(self, transport) -> None:
        body = b'{"ok": false, "error": "too many connections (http.max_connections); retry"}'
        transport.write(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                        b"Content-Length: " + str(len(body)).encode() + b"\r\nConnection: close"
                        b"\r\n\r\n" + body)
        transport.close()


def _guarded_site_class():
    from aiohttp import web

    class GuardedSite(web.TCPSite):
        """TCPSite whose connections go through a :class:`_ConnectionGuard`."""

        def __init__(self, runner, host, port, *, guard: _ConnectionGuard):
            super().__init__(runner, host, port)
            self._guard = guard

        async def start(self) -> None:
            await web.BaseSite.start(self)
            server = self._runner.server
            self._server = await asyncio.get_event_loop().create_server(
                lambda: self._guard.protocol(server), self._host, self._port,
                backlog=self._backlog, reuse_address=self._reuse_address)

    return GuardedSite


def _GuardedSite(runner, host, port, *, guard):  # noqa: N802 - a class, built lazily (aiohttp)
    return _guarded_site_class()(runner, host, port, guard=guard)


class HttpServer:
    """The web interface in a thread with its own event loop.

    ``HttpServer(backend, config)``; :meth:`start` binds (raising HttpError when it cannot) and
    returns once serving; :meth:`stop` closes connections and joins the thread.
    """

    def __init__(self, backend, config, *, listen: str | None = None):
        try:
            import aiohttp  # noqa: F401 - only checked here, used in the server thread
        except ImportError as exc:
            raise HttpError("http.listen / --http is set but aiohttp is not installed; install "
                            "it (pip install aiohttp) or leave http.listen empty") from exc
        self.backend = backend
        self.config = config
        self.http = config.http
        self.host, self.port = parse_listen(listen or self.http.listen)
        # loopback is no trust boundary on a shared machine: only an explicit
        # require_token = false serves without the token, and only there
        self.token_required = bool(self.http.require_token) or not is_loopback(self.host)
        self.token = load_or_create_token(self.http.token_file) if self.token_required else None
        self.url: str | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._started = threading.Event()

    def start(self, timeout_s: float = 30.0) -> str:
        self._thread = threading.Thread(target=self._run, name="http", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise HttpError(f"http: the web interface did not start within {timeout_s:g} s")
        if self._error is not None:
            raise HttpError(f"http.listen = {self.http.listen or f'{self.host}:{self.port}'!r}: "
                            f"cannot serve ({self._error}); choose another port or address"
                            ) from self._error
        return self.url

    def _run(self) -> None:
        from aiohttp import web

        from focusd.daemon.web.editor import session_options_from

        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        self._loop = loop
        try:
            app = create_app(self.backend, self.http, token=self.token, bound_host=self.host,
                             session_options=session_options_from(self.config))
            server_log = logging.getLogger("aiohttp.server")
            if _BAD_REQUEST_LOG not in server_log.filters:
                server_log.addFilter(_BAD_REQUEST_LOG)
            guard = _ConnectionGuard(loop, self.http.max_connections, self.http.header_timeout_s)
            app.middlewares.append(guard.middleware)
            loop.set_exception_handler(guard.exception_handler)
            self._runner = web.AppRunner(app, handle_signals=False, access_log=None,
                                         shutdown_timeout=2.0, keepalive_timeout=15.0)
            loop.run_until_complete(self._runner.setup())
            site = _GuardedSite(self._runner, self.host, self.port, guard=guard)
            loop.run_until_complete(site.start())
            host, port = self._runner.addresses[0][:2]
            self.port = int(port)
            shown = f"[{host}]" if ":" in str(host) else host
            self.url = f"http://{shown}:{self.port}/"
        except BaseException as exc:  # noqa: BLE001 - reported by start()
            self._error = exc
            self._started.set()
            if self._runner is not None:
                loop.run_until_complete(self._runner.cleanup())
            loop.close()
            return
        self._started.set()
        try:
            loop.run_forever()
        finally:
            loop.run_until_complete(self._runner.cleanup())
            loop.close()

    def info(self) -> dict[str, Any]:
        return {"url": self.url, "token_required": self.token_required,
                "token_file": self.http.token_file if self.token_required else None,
                "token": self.token}

    def stop(self) -> None:
        if self._loop is None or self._thread is None:
            return
        try:
            self._loop.call_soon_threadsafe(self._loop.stop)
        except RuntimeError:
            pass  # already closed
        self._thread.join(timeout=15)
        self._thread = None
