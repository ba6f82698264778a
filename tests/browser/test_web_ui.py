"""The page in headless Chromium on a phone-sized screen against a real daemon.

The simulated "layers" scene at 320x213 through a 28 mm f/4.5 lens: a cup card at 0.6 m fills
the left, a rocket card at 1.6 m the right, a cat at 1.0 m below them, grass at 3.5 m behind.
Flow: capture -> tap the cup to focus -> blur brush across the cup -> final render; the final
must change where the stroke was and nowhere far from it. Screenshots go to test-artifacts/.
"""

from __future__ import annotations

import json
import time
import urllib.request

import cv2
import numpy as np

W, H = 320, 213
CUP_XY = (70, 85)                     # image pixels on the cup (depth 1.67 dpt)
STROKE = [(45, 70), (70, 85), (100, 100)]
CUP_BOX = (slice(65, 110), slice(40, 105))   # rows, cols covered by the stroke's object
FAR_BOX = (slice(20, 200), slice(235, 320))  # the rocket card and grass: far from the cup card


def _to_page(box, xy):
    return box["x"] + (xy[0] + 0.5) / W * box["width"], box["y"] + (xy[1] + 0.5) / H * box["height"]


def _image(page, base_url: str, path: str) -> np.ndarray:
    resp = page.request.get(base_url.rstrip("/") + path)
    assert resp.ok, (path, resp.status, resp.text()[:200])
    img = cv2.imdecode(np.frombuffer(resp.body(), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[:2] == (H, W), path
    return img.astype(np.float32)


def _sharpness(img: np.ndarray, box) -> float:
    grey = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_BGR2GRAY).astype(np.float32)
    return float(cv2.Laplacian(grey, cv2.CV_32F)[box].var())


def _wait_final_after(page, previous: str | None, timeout_ms: float = 30_000) -> str:
    page.wait_for_function(
        "prev => document.body.dataset.finalRender && document.body.dataset.finalRender !== prev",
        arg=previous, timeout=timeout_ms)
    return page.evaluate("document.body.dataset.finalRender")


def _page_state(page) -> str:
    """What the page shows and knows, for a failure message."""
    return page.evaluate(
        "JSON.stringify({info: document.querySelector('#info').textContent, "
        "status: document.querySelector('#status').textContent, "
        "dataset: Object.assign({}, document.body.dataset), job: window.focusd.job, "
        "awaiting: window.focusd.awaiting, editable: window.focusd.editable, "
        "jobs: [...document.querySelectorAll('#jobs option')].map(o => o.textContent)})")


def _capture_new_job(page, timeout_ms: float = 90_000) -> str:
    """Press capture and wait for that capture's own first final render (the page may show a
    job an earlier test made); returns the job id."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    # render ids count per job (every job's first is "r1"): the new job's own final render is
    # the one that arrives once it is open (openJob clears latestFinal)
    before = page.evaluate("[document.body.dataset.job || '', document.body.dataset.finalRender || '']")
    page.click("#capture")
    try:
        page.wait_for_function(
            "prev => { const d = document.body.dataset, f = window.focusd; return d.job && "
            "d.job !== prev[0] && d.ready === d.job && f && f.job === d.job && f.info && "
            "f.latestFinal && d.finalRender; }",
            arg=before, timeout=timeout_ms)
    except PlaywrightTimeout:
        raise AssertionError(f"no final render of a new capture (before: {before}); the page: "
                             f"{_page_state(page)}") from None
    return page.evaluate("document.body.dataset.job")


def test_capture_tap_stroke_final(browser, web_daemon, artifacts):
    context = browser.new_context(viewport={"width": 412, "height": 860}, device_scale_factor=2,
                                  has_touch=True)
    page = context.new_page()
    problems: list[str] = []
    page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
    page.on("console", lambda msg: problems.append(msg.text) if msg.type == "error" else None)
    page.on("response", lambda r: problems.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    try:
        page.goto(web_daemon.link)
        page.wait_for_function("!document.querySelector('#status').textContent.includes('connect')")
        # phone-sized: nothing wider than the screen
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")

        job = _capture_new_job(page)  # sweep, prepare, first final
        first = page.evaluate("document.body.dataset.finalRender")
        assert page.evaluate("window.focusd.info.width") == W
        page.screenshot(path=str(artifacts / "01-captured.png"))

        ink = page.locator("#ink")
        ink.scroll_into_view_if_needed()
        box = ink.bounding_box()
        # tap the cup: a reduced depth of field focused at its depth
        page.mouse.click(*_to_page(box, CUP_XY))
        page.wait_for_function("document.querySelector('#photo').dataset.quality === 'preview'")
        page.click("#final")
        focused_id = _wait_final_after(page, first)
        focused = page.evaluate("window.focusd.latestFinal")
        assert focused["mode"] == "reduced" and abs(focused["focus_dpt"] - 1000 / 600) < 0.35
        page.screenshot(path=str(artifacts / "02-focused-on-cup.png"))

        # blur brush across the cup
        page.check("input[value=defocus]")
        ink.scroll_into_view_if_needed()  # the tools are below the photo on a phone
        box = ink.bounding_box()
        page.mouse.move(*_to_page(box, STROKE[0]))
        page.mouse.down()
        for a, b in zip(STROKE, STROKE[1:], strict=False):
            for t in np.linspace(0, 1, 8)[1:]:
                page.mouse.move(*_to_page(box, (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))))
        page.mouse.up()
        assert page.evaluate("window.focusd.strokes.length") == 1
        assert page.evaluate("window.focusd.strokes[0].kind") == "defocus"
        page.wait_for_function("document.querySelector('#photo').dataset.quality === 'preview'")
        page.screenshot(path=str(artifacts / "03-stroke-preview.png"))
        page.click("#final")
        stroked_id = _wait_final_after(page, focused_id)
        stroked = page.evaluate("window.focusd.latestFinal")
        assert stroked["mode"] == "freeform"

        # the paper's overlay colours: markup orange on the stroke
        page.select_option("#overlay-kind", "markup")
        page.wait_for_function("() => { const o = document.querySelector('#overlay'); "
                               "return !o.hidden && o.complete && o.naturalWidth > 0; }")
        page.screenshot(path=str(artifacts / "04-final-with-markup.png"))
        page.select_option("#overlay-kind", "depth")
        page.wait_for_function("() => document.querySelector('#overlay').src.includes('depth.png')"
                               " && document.querySelector('#overlay').naturalWidth > 0")
        page.screenshot(path=str(artifacts / "05-depth-overlay.png"))

        before = _image(page, web_daemon.url, focused["image"])
        after = _image(page, web_daemon.url, stroked["image"])
        cv2.imwrite(str(artifacts / "final-before-stroke.png"), before.astype(np.uint8))
        cv2.imwrite(str(artifacts / "final-after-stroke.png"), after.astype(np.uint8))
        # changed where the stroke was: the cup lost most of its detail...
        assert _sharpness(after, CUP_BOX) < 0.5 * _sharpness(before, CUP_BOX)
        assert float(np.abs(after - before)[CUP_BOX].mean()) > 3.0
        # ...and not elsewhere
        assert float(np.abs(after - before)[FAR_BOX].mean()) < 1.0
        download = page.get_attribute("#download", "href")
        assert download.endswith(f"{stroked_id}.jpg?download=1") and job in download
        assert not problems, problems
    finally:
        page.screenshot(path=str(artifacts / "99-last.png"))
        context.close()


def test_a_second_capture_opens_and_the_first_becomes_view_only(browser, web_daemon, artifacts):
    # its own first capture (whatever ran before on this daemon), then a second: the first job
    # is no longer the last capture, and its stack was not saved (outputs.save_stack = false),
    # so it can be viewed, not edited
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    problems: list[str] = []
    page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
    try:
        page.goto(web_daemon.link)
        page.wait_for_function("!document.querySelector('#status').textContent.includes('connect')")
        old_job = _capture_new_job(page)
        page.click("#capture")
        page.wait_for_function("prev => document.body.dataset.job !== prev && "
                               "document.body.dataset.finalRender", arg=old_job, timeout=60_000)
        new_job = page.evaluate("document.body.dataset.job")
        assert new_job > old_job
        page.select_option("#jobs", old_job)
        page.wait_for_function("() => document.querySelector('#photo').dataset.quality === 'file'"
                               " && document.querySelector('#photo').naturalWidth > 0")
        assert "view only" in page.text_content("#info")
        assert page.get_attribute("#download", "href").endswith(f"{old_job}/files/allfocus.jpg")
        page.screenshot(path=str(artifacts / "10-view-only-job.png"))
        assert not problems, problems
    finally:
        page.close()


def _wait_job_done(daemon, job: str, timeout_s: float = 60.0) -> None:
    """Poll the daemon's status (not through the page) until ``job`` is done."""
    request = urllib.request.Request(daemon.url.rstrip("/") + "/api/status",
                                     headers={"Authorization": f"Bearer {daemon.token}"})
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        with urllib.request.urlopen(request, timeout=10) as resp:
            recent = json.load(resp).get("recent") or []
        if any(j.get("job") == job and j.get("state") == "done" for j in recent):
            return
        time.sleep(0.1)
    raise AssertionError(f"job {job} not done within {timeout_s} s")


def test_a_capture_done_before_its_reply_arrives_still_opens(browser, web_daemon):
    # The page learns that its capture is done from the status events, which the daemon sends
    # only when its status changes. On a slow link or a busy daemon the reply to the capture
    # request can arrive after the job is done, when that event has gone by: the page must
    # open the job all the same. The reply is held here until the job is done and the page
    # has had the status event (polled every 0.25 s).
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    held: list[str] = []

    def hold_reply(route):
        reply = route.fetch()
        job = reply.json()["job"]
        held.append(job)
        _wait_job_done(web_daemon, job)
        time.sleep(1.0)
        route.fulfill(response=reply)

    try:
        page.goto(web_daemon.link)
        page.wait_for_function("!document.querySelector('#status').textContent.includes('connect')")
        page.route("**/api/capture", hold_reply)
        page.click("#capture")
        while not held:  # the handler runs while Playwright waits
            page.wait_for_timeout(100)
        # this capture's own job opened and rendered (not a job an earlier test left open)
        page.wait_for_function(
            "job => document.body.dataset.ready === job && window.focusd.job === job && "
            "window.focusd.latestFinal", arg=held[0], timeout=30_000)
        assert len(held) == 1
    finally:
        page.close()


def test_token_login_in_the_page(browser, start_web_daemon, artifacts):
    daemon = start_web_daemon("http.require_token=true",
                              'camera.options={scene="layers", size=[64, 48], timing={realtime=false}}')
    page = browser.new_page(viewport={"width": 412, "height": 860})
    try:
        page.goto(daemon.url)
        page.wait_for_selector("#login:not([hidden])")
        page.fill("#token", "not-the-token-at-all")
        page.click("#login button")
        page.wait_for_function("document.querySelector('#info').textContent.includes('wrong token')")
        token = (daemon.log_path.parent / "out" / "http-token").read_text().strip()
        page.fill("#token", token)
        page.click("#login button")
        page.wait_for_selector("#login", state="hidden")
        page.wait_for_function("document.querySelector('#status').textContent.includes('idle')")
        # the cookie is HttpOnly: the page's scripts never see the token
        assert token not in page.evaluate("document.cookie")
        page.screenshot(path=str(artifacts / "20-after-login.png"))
        # the link `focusd status` prints logs in too
        other = browser.new_page()
        other.goto(f"{daemon.url}?token={token}")
        other.wait_for_function("document.querySelector('#status').textContent.includes('idle')")
        assert other.url == daemon.url
        other.close()
    finally:
        page.close()
