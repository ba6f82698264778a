"""The web API over real HTTP against an in-process daemon (simulated camera, 160x120, 6 slices).

Known answers come from the simulator's "layers" scene: a cup card at 0.6 m (1.67 dpt) in front
of a cat at 1.0 m, a rocket at 1.6 m and grass at 3.5 m (0.29 dpt).
"""

from __future__ import annotations

import dataclasses
import http.client
import json
import os
import stat
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("aiohttp", reason="the web interface needs aiohttp (pip install aiohttp)")

from focusd.daemon.backend import ServiceBackend  # noqa: E402
from focusd.daemon.config import load_config  # noqa: E402
from focusd.daemon.service import Service  # noqa: E402
from focusd.daemon.web.server import HttpServer  # noqa: E402

W, H = 160, 120
SIM = f'camera.options={{scene="layers", size=[{W}, {H}], optics="dslr", timing={{realtime=false}}}}'
# The layers scene through the simulated 28 mm f/4.5 camera at this size (measured on the
# daemon's own renders): the cup card fills the upper left, grass runs along the bottom edge.
CUP_XY, CUP_DPT = (35, 50), 1000 / 600
GRASS_XY, GRASS_DPT = (40, 112), 1000 / 3500
CUP_BOX = (slice(40, 60), slice(20, 50))  # rows, cols inside the cup card
DEPTH_TOLERANCE_DPT = 0.35  # the slices are 0.5 dpt apart


def _config(out: Path, *extra: str):
    return load_config(None, [SIM, "sweep.slices=6", "sweep.near_dpt=2.5", "sweep.far_dpt=0.0",
                              'http.listen="127.0.0.1:0"', "http.preview_max_px=96",
                              "http.max_strokes=8", "http.max_body_bytes=4096", *extra],
                       output_dir=out, socket_path=out / "c.sock")


class Client:
    """A tiny JSON-over-HTTP client (stdlib only: the real wire, no test shortcuts)."""

    def __init__(self, url: str, *, token: str | None = None):
        rest = url.split("//", 1)[1].rstrip("/")
        self.host, port = rest.rsplit(":", 1)
        self.port = int(port)
        self.token = token

    def call(self, method: str, path: str, body=None, *, headers=None, raw: bytes | None = None,
             timeout: float = 60.0):
        conn = http.client.HTTPConnection(self.host, self.port, timeout=timeout)
        h = {"Content-Type": "application/json"} if method == "POST" else {}
        if self.token:
            h["Authorization"] = f"Bearer {self.token}"
        h.update(headers or {})
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        if method == "POST" and data is None:
            data = b"{}"
        conn.request(method, path, body=data, headers=h)
        resp = conn.getresponse()
        payload = resp.read()
        conn.close()
        ctype = resp.getheader("Content-Type", "")
        if ctype.startswith("application/json"):
            return resp.status, json.loads(payload), resp
        return resp.status, payload, resp

    def ok(self, method: str, path: str, body=None, **kw):
        status, doc, _ = self.call(method, path, body, **kw)
        assert status in (200, 202), (status, doc)
        return doc

    def image(self, path: str) -> np.ndarray:
        status, data, resp = self.call("GET", path)
        assert status == 200, (status, data)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None, resp.getheader("Content-Type")
        return img.astype(np.float32)


def wait_job(client: Client, job: str, timeout: float = 60.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        doc = client.ok("GET", f"/api/jobs/{job}")
        if doc.get("state") == "done":
            return doc
        time.sleep(0.1)
    raise AssertionError(f"job {job} did not finish")


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    out = tmp_path_factory.mktemp("http")
    service = Service(_config(out))
    service.start()
    try:
        client = Client(service.http.url, token=service.http.token)  # loopback needs it too
        job = client.ok("POST", "/api/capture")["job"]
        assert wait_job(client, job)["status"] == "ok"
        yield service, client, job
    finally:
        service.shutdown()


def sharpness(img: np.ndarray, box) -> float:
    grey = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_BGR2GRAY).astype(np.float32)
    return float(cv2.Laplacian(grey, cv2.CV_32F)[box].var())


def test_page_status_and_listing(daemon):
    service, client, job = daemon
    status, page, _ = client.call("GET", "/")
    assert status == 200 and b'<script type="module" src="/static/app.js">' in page
    for name in ("app.js", "style.css"):
        assert client.call("GET", f"/static/{name}")[0] == 200
    doc = client.ok("GET", "/api/status")
    assert doc["ok"] and doc["camera"]["ok"] and doc["token_required"] is True
    assert "token" not in doc["http"]
    listing = client.ok("GET", "/api/jobs")
    # this fixture's capture is listed, done; while it is the only one it is editable (tests
    # that run before this one on the shared daemon may have made more, which change that)
    entries = {j["job"]: j for j in listing["jobs"]}
    assert job in entries and entries[job]["status"] == "ok"
    if len(entries) == 1:
        assert entries[job]["editable"]
    thumb = client.image(f"/api/jobs/{job}/files/allfocus.jpg?w=64")
    assert thumb.shape[1] == 64


def test_tap_to_focus_finds_the_true_depth_and_previews_are_small(daemon):
    _, client, job = daemon
    info = client.ok("POST", f"/api/jobs/{job}/session")
    assert (info["width"], info["height"]) == (W, H)
    assert max(info["preview_width"], info["preview_height"]) == 96 and info["physical"]
    for (x, y), truth in ((CUP_XY, CUP_DPT), (GRASS_XY, GRASS_DPT)):
        depth = client.ok("GET", f"/api/jobs/{job}/depth?x={x}&y={y}")["depth"]
        assert abs(depth - truth) < DEPTH_TOLERANCE_DPT, (x, y, depth, truth)
        for quality in ("preview", "final"):
            r = client.ok("POST", f"/api/jobs/{job}/render",
                          {"quality": quality, "focus": [x, y], "f_number": 0.45})
            assert r["mode"] == "reduced" and r["focus_dpt"] == pytest.approx(depth)
            img = client.image(r["image"])
            expect = (W, H) if quality == "final" else (info["preview_width"],
                                                        info["preview_height"])
            assert (img.shape[1], img.shape[0]) == expect
    # focused on the grass the near cup is blurred; focused on the cup it is sharp
    on_cup = client.image(client.ok("POST", f"/api/jobs/{job}/render", {
        "quality": "final", "focus": list(CUP_XY), "f_number": 0.45})["image"])
    on_grass = client.image(client.ok("POST", f"/api/jobs/{job}/render", {
        "quality": "final", "focus": list(GRASS_XY), "f_number": 0.45})["image"])
    assert sharpness(on_cup, CUP_BOX) > 2.0 * sharpness(on_grass, CUP_BOX)


def test_defocus_stroke_blurs_its_object_only(daemon):
    _, client, job = daemon
    base = client.ok("POST", f"/api/jobs/{job}/render", {"quality": "final"})
    stroke = {"kind": "defocus", "points": [[25, 45], [45, 55]], "radius_px": 5, "strength": 1.0}
    edited = client.ok("POST", f"/api/jobs/{job}/render",
                       {"quality": "final", "strokes": [stroke]})
    assert base["mode"] == "allfocus" and edited["mode"] == "freeform"
    a, b = client.image(base["image"]), client.image(edited["image"])
    assert sharpness(b, CUP_BOX) < 0.5 * sharpness(a, CUP_BOX)
    far = np.abs(b - a)[:, 120:]  # the right side: grass and the rocket's far edge
    assert float(far.mean()) < 2.0
    for path in (edited["defocus"], edited["markup"]):
        overlay = client.image(path)
        assert overlay.shape[:2] == (H, W)
    markup = client.image(edited["markup"])
    # the paper's colours: orange (blur) on the stroke, white far away
    b_, g_, r_ = markup[50, 35]
    assert r_ > 200 and b_ < 120
    assert markup[110, 150].min() > 240
    status, data, resp = client.call("GET", base["image"] + "?download=1")
    assert status == 200 and "attachment" in resp.getheader("Content-Disposition")


def test_bad_requests_get_json_errors(daemon):
    service, client, job = daemon
    render = f"/api/jobs/{job}/render"
    cases = [
        ("POST", render, None, b"x" * 5000, 413),
        ("POST", render, {"strokes": [{"kind": "defocus", "points": [[1, 1]], "radius_px": 2}] * 9},
         None, 400),
        ("POST", render, {"strokes": [{"kind": "defocus", "points": [[500, 1]], "radius_px": 2}]},
         None, 400),
        ("POST", render, {"quality": "poster"}, None, 400),
        ("POST", render, {"colour": 1}, None, 400),
        ("POST", render, {"focus": [1, 2], "focus_dpt": 1.0}, None, 400),
        ("POST", render, None, b"{not json", 400),
        ("POST", "/api/jobs/not-a-job/render", {}, None, 400),
        ("GET", "/api/jobs/..%2F..%2Fetc/files/passwd", None, None, 400),
        ("GET", f"/api/jobs/{job}/files/..%2Fjob.json", None, None, 400),
        ("GET", f"/api/jobs/{job}/files/.hidden.jpg", None, None, 400),
        ("GET", f"/api/jobs/{job}/files/missing.jpg", None, None, 404),
        ("GET", "/api/jobs/20200101-000000-9999", None, None, 404),
        ("POST", "/api/jobs/20200101-000000-9999/session", {}, None, 404),
        ("GET", f"/api/jobs/{job}/renders/r999.jpg", None, None, 404),
        ("GET", f"/api/jobs/{job}/depth?x=1000&y=0", None, None, 400),
        ("GET", "/static/../http.py", None, None, 404),
        ("GET", "/api/nothing", None, None, 404),
    ]
    for method, path, body, raw, expect in cases:
        status, doc, _ = client.call(method, path, body, raw=raw)
        assert status == expect, (path, body, status, doc)
        assert doc["ok"] is False and doc["error"], (path, doc)
    # POSTs must be JSON and same-origin (no cross-site form posts)
    status, doc, _ = client.call("POST", "/api/capture", headers={"Content-Type": "text/plain"})
    assert status == 415 and not doc["ok"]
    status, doc, _ = client.call("POST", "/api/capture", headers={"Origin": "http://evil.example"})
    assert status == 403 and "cross-origin" in doc["error"]
    # a rebinding page (Host evil.example) has no token: the token keeps it out
    status, doc, _ = Client(service.http.url).call("GET", "/api/status",
                                                   headers={"Host": "evil.example"})
    assert status == 401
    # a finished job without a stack (not the last capture, no stack/) is not editable
    store = service.store
    other = store.next_job_id()
    store.commit(store.begin(other), other, {"status": "ok"})
    status, doc, _ = client.call("POST", f"/api/jobs/{other}/session")
    assert status == 409 and "save_stack" in doc["error"]


def test_token_required_off_loopback(daemon, tmp_path):
    service, _, job = daemon
    config = _config(Path(service.config.outputs.directory), 'http.listen="0.0.0.0:0"',
                     f'http.token_file="{tmp_path / "token"}"')
    server = HttpServer(ServiceBackend(service), config)
    url = server.start()
    try:
        token_file = tmp_path / "token"
        assert stat.S_IMODE(os.stat(token_file).st_mode) == 0o600
        token = token_file.read_text().strip()
        assert len(token) >= 32 and server.info()["token"] == token
        client = Client(url.replace("0.0.0.0", "127.0.0.1"))
        assert client.call("GET", "/")[0] == 200  # the page itself asks for the token
        for headers in ({}, {"Authorization": "Bearer wrong-token-wrong-token"},
                        {"Cookie": "focusd_token=nope"}):
            status, doc, _ = client.call("GET", "/api/status", headers=headers)
            assert status == 401 and not doc["ok"], headers
        status, doc, _ = client.call("POST", f"/api/jobs/{job}/render", {})
        assert status == 401
        status, doc, _ = client.call("GET", "/?token=wrong")
        assert status == 401
        status, _, resp = client.call("GET", f"/?token={token}")
        assert status == 303 and "focusd_token=" in resp.getheader("Set-Cookie")
        assert "HttpOnly" in resp.getheader("Set-Cookie")
        assert client.call("GET", "/api/status", headers={"Cookie": f"focusd_token={token}"}
                           )[0] == 200
        client.token = token
        assert client.ok("GET", "/api/status")["token_required"] is True
        status, doc, _ = client.call("POST", "/api/login", {"token": "bad"})
        assert status == 401
    finally:
        server.stop()
    # the token survives a restart
    again = HttpServer(ServiceBackend(service), config)
    assert again.token == token


def test_concurrent_clients_render_while_a_capture_runs(daemon):
    service, client, job = daemon
    errors, finals = [], []
    started = threading.Barrier(5)

    def editor(i: int):
        try:
            started.wait(10)
            for k in range(3):
                r = client.ok("POST", f"/api/jobs/{job}/render",
                              {"quality": "preview", "focus": [20 + 30 * i, 30 + 10 * k],
                               "f_number": 0.5})
                assert client.image(r["image"]).shape[1] == 96
            finals.append(client.ok("POST", f"/api/jobs/{job}/render", {"quality": "final"}))
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=editor, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    started.wait(10)
    captured = client.ok("POST", "/api/capture")["job"]
    for t in threads:
        t.join(60)
    assert not errors, errors
    assert len(finals) == 4 and all(f["width"] == W for f in finals)
    done = wait_job(client, captured)
    assert done["status"] == "ok"
    # the new capture is editable straight from RAM
    assert client.ok("POST", f"/api/jobs/{captured}/session")["width"] == W


class _SlowBackend:
    """A backend whose stacks take until ``release`` to load (to fill the render queue)."""

    def __init__(self):
        self.release = threading.Event()
        self.loading = threading.Semaphore(0)  # released once per load begun

    def status(self):
        return {"ok": True, "state": "idle"}

    def job(self, job_id):
        return {"ok": True, "job": job_id, "state": "done"}

    def editable(self, job_id):
        return True

    def load_stack(self, job_id):
        from focusd.pipeline.errors import ImageIOError

        self.loading.release()
        self.release.wait(30)
        raise ImageIOError(f"job {job_id}: stack files gone")


def test_pending_renders_are_bounded(tmp_path):
    # two render threads, so both pending renders are loading (observable) when the third comes
    config = _config(tmp_path, "http.max_pending_renders=2", "http.render_threads=2")
    backend = _SlowBackend()
    server = HttpServer(backend, config)
    client = Client(server.start(), token=server.token)
    results = []
    try:
        threads = [threading.Thread(target=lambda j=j: results.append(client.call(
            "POST", f"/api/jobs/20261213-000000-000{j}/session")[:2])) for j in (1, 2)]
        for t in threads:
            t.start()
        for _ in threads:  # both renders are under way (an event, not a fixed sleep)
            assert backend.loading.acquire(timeout=30)
        status, doc, _ = client.call("POST", "/api/jobs/20261213-000000-0003/session")
        assert status == 503 and "max_pending_renders" in doc["error"]
        backend.release.set()
        for t in threads:
            t.join(30)
        # a failing load is a JSON 500 naming the problem, and the server keeps serving
        assert [s for s, _ in results] == [500, 500]
        assert "gone" in results[0][1]["error"]
        assert client.ok("GET", "/api/status")["ok"]
    finally:
        backend.release.set()
        server.stop()


def test_events_stream_reports_renders(daemon):
    _, client, job = daemon
    conn = http.client.HTTPConnection(client.host, client.port, timeout=30)
    conn.request("GET", "/api/events", headers={"Authorization": f"Bearer {client.token}"})
    resp = conn.getresponse()
    assert resp.status == 200 and resp.getheader("Content-Type").startswith("text/event-stream")
    first = resp.readline()
    assert first == b"event: status\n"
    rendered = {}

    def render():
        rendered.update(client.ok("POST", f"/api/jobs/{job}/render", {"quality": "final"}))

    t = threading.Thread(target=render)
    t.start()
    seen = []
    end = time.monotonic() + 30
    while time.monotonic() < end:
        line = resp.readline().decode()
        if line.startswith("event: "):
            kind = line[7:].strip()
            data = json.loads(resp.readline().decode()[6:])
            seen.append((kind, data))
            if kind == "render" and data.get("stage") == "done":
                break
    t.join(30)
    conn.close()
    stages = [d["stage"] for k, d in seen if k == "render"]
    assert stages[0] == "start" and stages[-1] == "done" and "composite" in stages
    assert {d["render"] for k, d in seen if k == "render"} == {rendered["render"]}


# -- the edit session and its request parsing, without HTTP ------------------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from focusd.daemon.output_images import encode_for, preview_srgb8  # noqa: E402
from focusd.daemon.web.editor import EditError, EditorPool, EditSession, RenderRequest  # noqa: E402


@pytest.mark.parametrize("body, fragment", [
    ([], "JSON object"),
    ({"quality": "best"}, "quality"),
    ({"focus": [1]}, "focus must be [x, y]"),
    ({"focus": [1, float("nan")]}, "focus y"),
    ({"focus_dpt": -1}, ">= 0"),
    ({"f_number": 0}, "positive"),
    ({"f_number": 1, "k": 1}, "not both"),
    ({"strokes": {}}, "list"),
    ({"strokes": [{"kind": "focus", "points": [[0, 0]] * 5, "radius_px": 1}] * 2}, "max_points"),
    ({"halo": "yes"}, "halo"),
])
def test_render_request_rejects_with_a_named_field(body, fragment):
    with pytest.raises(EditError, match=None) as info:
        RenderRequest.from_json(body, max_strokes=4, max_points=8)
    assert fragment in str(info.value)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 20), st.integers(1, 20), st.sampled_from([255.0, 65535.0]), st.data())
def test_display_conversion_matches_the_output_encoder(h, w, scale, data):
    values = data.draw(st.lists(st.floats(0, scale * 1.2, width=32), min_size=h * w * 3,
                                max_size=h * w * 3))
    image = np.array(values, np.float32).reshape(h, w, 3)
    fast = preview_srgb8(image, "srgb", scale).astype(int)
    reference = encode_for("jpeg", image, "srgb", scale).astype(int)
    # equal up to rounding exact halves (OpenCV rounds them to even)
    assert np.abs(fast - reference).max() <= 1
    scaled = image.astype(np.float64) * (255.0 / scale)
    not_a_tie = np.abs(scaled - np.floor(scaled) - 0.5) > 1e-3
    assert np.array_equal(fast[not_a_tie], reference[not_a_tie])


@pytest.fixture(scope="module")
def small_stack():
    from focusd.drivers.sim.render import simulate_scene

    return simulate_scene("layers", width=96, height=64, slices=5, camera="dslr", near_dpt=2.5,
                          far_dpt=0.0).to_focal_stack()


def test_pool_opens_each_job_once_and_drops_the_least_recent(small_stack):
    loads = []
    gate = threading.Event()

    def load(job):
        loads.append(job)
        gate.wait(10)
        if job == "bad":
            raise EditError("bad job")
        return small_stack

    pool = EditorPool(load, max_sessions=2)
    got = []
    threads = [threading.Thread(target=lambda: got.append(pool.get("a"))) for _ in range(3)]
    for t in threads:
        t.start()
    time.sleep(0.2)
    gate.set()
    for t in threads:
        t.join(30)
    assert loads == ["a"] and len(got) == 3 and got[0] is got[1] is got[2]
    pool.get("b")
    pool.get("a")  # a is now the most recent
    pool.get("c")
    assert pool.jobs() == ["a", "c"] and loads == ["a", "b", "c"]
    with pytest.raises(EditError, match="bad job"):
        pool.get("bad")


def test_without_optics_refocus_uses_the_flip_factor_and_strokes_explain(small_stack):
    from focusd.pipeline.stack import CameraInfo, FocalStack

    bare = FocalStack(small_stack.frames, [dataclasses.replace(f, f_number=None)
                                           for f in small_stack.info], CameraInfo(),
                      color="srgb")
    session = EditSession("bare", bare, preview_max_px=48)
    assert session.info()["units"] == "slice_index"
    r = session.render(RenderRequest(quality="final", focus_xy=(20.0, 20.0)))
    assert r.mode == "reduced" and r.settings["k"] == 1.0 and r.image.shape == (64, 96, 3)
    with pytest.raises(EditError, match="optics"):
        session.render(RenderRequest(strokes=({"kind": "defocus", "points": [[5, 5]],
                                               "radius_px": 3},)))


def test_a_plain_folder_refocuses_by_the_slice_under_the_tap(small_stack):
    # no lens positions at all (a folder of images): a tap picks the slice in which the
    # tapped object is sharpest, and k = 1 flips the defocus about it
    from focusd.pipeline.stack import CameraInfo, FocalStack, FrameInfo

    bare = FocalStack(small_stack.frames, [FrameInfo() for _ in small_stack.info], CameraInfo(),
                      color="srgb")
    session = EditSession("plain", bare, preview_max_px=48)
    tap = (20.0, 20.0)
    r = session.render(RenderRequest(quality="final", focus_xy=tap))
    assert r.mode == "reduced" and r.settings["k"] == 1.0 and r.focus_dpt is None
    assert r.focus_index == pytest.approx(session.full.index_at(*tap))
    assert r.summary()["focus_index"] == r.focus_index
    sharp = session.render(RenderRequest(quality="final"))
    assert sharp.mode == "allfocus" and not np.array_equal(sharp.image, r.image)
    # the preview focuses at the same slice (read from the full-resolution depth)
    preview = session.render(RenderRequest(quality="preview", focus_xy=tap))
    assert preview.focus_index == r.focus_index


def test_a_plain_folder_takes_blur_and_pilot_strokes():
    # frames only, but enough blur growth per slice to measure (f/1.4): the brushes work in
    # measured slice steps
    from focusd.drivers.sim.render import simulate_stack
    from focusd.drivers.sim.scene import SimOptics, make_scene
    from focusd.pipeline.stack import CameraInfo, FocalStack, FrameInfo

    w, h = 144, 96
    sim = simulate_stack(make_scene("layers"), SimOptics(28.0, 1.4, 22.3 / w, w, h, 0.0, 2.5),
                         np.linspace(0, 2.5, 6), seed=3)
    frames = FocalStack(sim.frames, [FrameInfo() for _ in sim.frames], CameraInfo(),
                        color="srgb")
    session = EditSession("plain", frames, preview_max_px=72)
    cat = cv2.erode((np.abs(sim.depth_dpt - 1.0) < 0.05).astype(np.uint8),
                    np.ones((13, 13), np.uint8)).astype(bool)
    ys, xs = np.nonzero(cat)
    point = [float(np.median(xs)), float(np.median(ys))]
    stroke = {"kind": "defocus", "points": [point], "radius_px": 4}
    sharp = session.render(RenderRequest(quality="final"))
    blurred = session.render(RenderRequest(quality="final", strokes=(stroke,)))
    assert blurred.mode == "freeform"

    def detail(img, mask):
        g = cv2.cvtColor(img.astype(np.float32), cv2.COLOR_RGB2GRAY)
        return float(np.mean(np.abs(cv2.Laplacian(cv2.GaussianBlur(g, (0, 0), 0.8), -1))[mask]))

    assert detail(blurred.image, cat) < 0.75 * detail(sharp.image, cat)
    # the spread stops at the cat's edges (depth edges in slice steps without optics)
    rest = cv2.erode((np.abs(sim.depth_dpt - 1.0) > 0.3).astype(np.uint8),
                     np.ones((9, 9), np.uint8)).astype(bool)
    assert detail(blurred.image, rest) == pytest.approx(detail(sharp.image, rest), rel=0.1)
    # the prefetch spreads the strokes ahead of the final render here too
    assert session.prefetch_final_markup(RenderRequest(quality="preview", strokes=(stroke,)))
    pilot = session.render(RenderRequest(quality="final", strokes=(
        {"kind": "pilot", "points": [point], "radius_px": 4},)))
    assert pilot.mode == "freeform" and pilot.settings["units"] == "slice_index"


def test_listen_address_is_checked_and_a_busy_port_is_a_clear_error(tmp_path):
    import subprocess
    import sys

    from focusd.daemon.config import ConfigError
    from focusd.daemon.web.server import HttpError

    with pytest.raises(ConfigError, match="http.listen"):
        load_config(None, ['http.listen="localhost"'], output_dir=tmp_path)
    shown = subprocess.run([sys.executable, "-m", "focusd.daemon.cli", "run", "--check",
                            "--output", str(tmp_path), "--http", "0.0.0.0:8123"],
                           capture_output=True, text=True, timeout=60, check=True)
    http_cfg = json.loads(shown.stdout)["http"]
    assert http_cfg["listen"] == "0.0.0.0:8123"
    assert http_cfg["token_file"] == str(tmp_path / "http-token")
    first = HttpServer(_SlowBackend(), _config(tmp_path))
    url = first.start()
    try:
        port = url.rstrip("/").rsplit(":", 1)[1]
        with pytest.raises(HttpError, match="cannot serve"):
            HttpServer(_SlowBackend(), _config(tmp_path, f'http.listen="127.0.0.1:{port}"')).start()
    finally:
        first.stop()


def test_focusd_status_prints_the_web_link(daemon, capsys):
    import argparse

    from focusd.daemon.commands import status as cmd_status

    service, client, _ = daemon
    args = argparse.Namespace(socket=str(service.config.socket_path), json=False)
    assert cmd_status.run(args) == 0
    out = capsys.readouterr().out
    # the token is required on loopback too: the owner's link carries it
    assert f"web: {service.http.url}?token={service.http.token}\n" in out


def test_prefetched_markup_gives_the_same_final(small_stack):
    stroke = {"kind": "defocus", "points": [[20, 20], [40, 30]], "radius_px": 4, "strength": 0.8}
    request = RenderRequest(quality="final", focus_xy=(60.0, 30.0), f_number=1.0,
                            strokes=(stroke,))
    warm, cold = EditSession("warm", small_stack), EditSession("cold", small_stack)
    assert warm.prefetch_final_markup(dataclasses.replace(request, quality="preview"))
    assert [k[0] for k in warm._markups] == ["final"]
    a, b = warm.render(request), cold.render(request)
    assert a.mode == b.mode == "freeform"
    assert np.array_equal(a.image, b.image) and np.array_equal(a.markup, b.markup)
    assert len(warm._markups) == 1  # the final used the prefetched spread
    # nothing to prefetch: no area strokes, or pilot strokes (freeform_defocus spreads those)
    assert not warm.prefetch_final_markup(RenderRequest(quality="preview"))
    assert not warm.prefetch_final_markup(RenderRequest(strokes=(
        {"kind": "pilot", "points": [[5, 5]], "radius_px": 3}, stroke)))


def test_loopback_needs_the_token_unless_explicitly_opted_out(tmp_path):
    """Issue 15 item 5: any local user can reach a loopback port, so the token is required
    there by default; ``http.require_token = false`` (one-user machines) serves without it on
    loopback only, and then only this machine's Host names (DNS rebinding)."""
    for sub in "abc":
        (tmp_path / sub).mkdir()
    server = HttpServer(_SlowBackend(), _config(tmp_path / "a"))
    url = server.start()
    try:
        assert server.token_required and server.token
        assert Client(url).call("GET", "/api/status")[0] == 401
        assert Client(url, token=server.token).call("GET", "/api/status")[0] == 200
    finally:
        server.stop()
    open_server = HttpServer(_SlowBackend(), _config(tmp_path / "b", "http.require_token=false"))
    url = open_server.start()
    try:
        assert not open_server.token_required
        assert Client(url).call("GET", "/api/status")[0] == 200
        assert Client(url).call("GET", "/api/status", headers={"Host": "evil.example"})[0] == 403
    finally:
        open_server.stop()
    # off loopback, false is ignored: the token stays required
    off = HttpServer(_SlowBackend(), _config(tmp_path / "c", "http.require_token=false",
                                             'http.listen="0.0.0.0:0"'))
    assert off.token_required


def test_half_open_connections_are_capped_and_timed_out(tmp_path):
    """Issue 15 item 6: clients that open connections and send partial headers can hold at
    most ``max_connections``; past that they get 503 at once, each is closed after
    ``header_timeout_s``, and a real client is served throughout (or right after)."""
    import socket as sk

    server = HttpServer(_SlowBackend(), _config(tmp_path, "http.max_connections=8",
                                                "http.header_timeout_s=1.0"))
    url = server.start()
    client = Client(url, token=server.token)
    held = []
    try:
        t0 = time.monotonic()
        for _ in range(40):
            s = sk.create_connection((client.host, client.port), timeout=5)
            s.sendall(b"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")  # never ends
            held.append(s)
        refused = 0
        for s in held[8:]:
            data = s.recv(4096)
            refused += data.startswith(b"HTTP/1.1 503")
        assert refused == 32, refused
        # the eight held ones are closed by the server after the header timeout
        for s in held[:8]:
            s.settimeout(5)
            assert s.recv(4096) == b""  # EOF: closed by the server
        assert time.monotonic() - t0 < 5
        status, doc, _ = client.call("GET", "/api/status")
        assert status == 200 and doc["ok"]
    finally:
        for s in held:
            s.close()
        server.stop()
