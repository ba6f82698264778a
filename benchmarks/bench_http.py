"""Benchmark: latency per edit of the web interface on loopback.

A simulated 960x640x32 stack ("layers" scene, 28 mm f/4.5, 0..2.5 dpt) is served as one job by
the real :class:`focusd.daemon.web.server.HttpServer` (own thread and event loop, render thread pool)
and edited over HTTP like the page does: open the session (align + depth, once), then for each
kind of edit a preview (reduced resolution, no halo correction) and a final (full size,
halo-free). Per edit: server time (compositing + JPEG encoding, measured in the server) and the
round trip the client sees (POST the edit, GET the JPEG; keep-alive connection).

Goal on a 2-core machine: preview under 0.3 s, final under 1 s (the paper's server: ~10 s).

Run::

    .venv/bin/python benchmarks/bench_http.py                   # 960x640x32, 10 edits each
    .venv/bin/python benchmarks/bench_http.py --size 480x320 --slices 16 --repeat 5

The simulated stack is cached in ``--cache`` (default: a folder in the system temp directory):
the first run spends a minute or two rendering it.
"""

from __future__ import annotations

import argparse
import http.client
import json
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from focusd.daemon.config import load_config
from focusd.daemon.web.server import HttpServer
from focusd.pipeline.stack import read_stack, write_stack

JOB = "20260101-000000-0001"


class OneStackBackend:
    """The web API's view of a daemon holding a single recorded stack as job ``JOB``."""

    def __init__(self, stack, root: Path):
        self.stack, self.root = stack, root

    def status(self):
        return {"ok": True, "state": "idle", "status_text": "benchmark", "camera": {"ok": True}}

    def list_jobs(self):
        return {"jobs": [{"job": JOB, "status": "ok", "editable": True}], "active": []}

    def job(self, job_id):
        return {"ok": True, "job": job_id, "state": "done", "status": "ok", "editable": True}

    def job_dir(self, job_id):
        return self.root / job_id

    def editable(self, job_id):
        return job_id == JOB

    def load_stack(self, job_id):
        return self.stack

    def capture(self):
        raise NotImplementedError("the benchmark has no camera")

    cancel = capture


def simulated_stack(cache: Path, width: int, height: int, slices: int):
    folder = cache / f"layers-dslr-{width}x{height}x{slices}"
    if (folder / "stack.json").is_file():
        return read_stack(folder)
    from focusd.drivers.sim.render import simulate_scene

    print(f"rendering a {width}x{height}x{slices} simulated stack into {folder} (once)...")
    t0 = time.perf_counter()
    sim = simulate_scene("layers", width=width, height=height, slices=slices, camera="dslr",
                         near_dpt=2.5, far_dpt=0.0)
    print(f"  {time.perf_counter() - t0:.0f} s")
    cache.mkdir(parents=True, exist_ok=True)
    write_stack(sim.to_focal_stack(), folder, overwrite=True)
    return read_stack(folder)


class Loopback:
    def __init__(self, url: str):
        host, port = url.split("//", 1)[1].rstrip("/").rsplit(":", 1)
        self.conn = http.client.HTTPConnection(host, int(port), timeout=120)

    def call(self, method: str, path: str, body=None) -> tuple[int, bytes]:
        headers = {"Content-Type": "application/json"} if method == "POST" else {}
        data = json.dumps(body or {}).encode() if method == "POST" else None
        self.conn.request(method, path, body=data, headers=headers)
        resp = self.conn.getresponse()
        return resp.status, resp.read()

    def json(self, method: str, path: str, body=None) -> dict:
        status, data = self.call(method, path, body)
        doc = json.loads(data)
        if status != 200:
            raise SystemExit(f"{method} {path}: {status} {doc}")
        return doc


def edits(w: int, h: int, i: int) -> dict[str, dict]:
    """The page's kinds of edit, varied by ``i`` so nothing can be cached, except: "slider +
    stroke" moves the aperture under a fixed stroke (its spread markup is cached) and "stroke,
    previewed" renders the final after the stroke's preview, as the page does (the server
    spreads the stroke at full size meanwhile)."""
    x, y = w * (0.15 + 0.05 * (i % 5)), h * (0.35 + 0.04 * (i % 4))
    stroke = [[w * 0.1 + i, h * 0.35], [w * 0.3, h * 0.5 - i]]
    return {
        "tap to focus": {"focus": [x, y], "f_number": 1.0},
        "aperture slider": {"focus": [w * 0.2, h * 0.45], "f_number": 0.5 + 0.1 * i},
        "defocus stroke": {"focus": [w * 0.6, h * 0.5], "f_number": 1.0, "strokes": [
            {"kind": "defocus", "points": stroke, "radius_px": w / 40, "strength": 1.0}]},
        "stroke, previewed": {"focus": [w * 0.6, h * 0.5], "f_number": 1.0, "strokes": [
            {"kind": "defocus", "points": [[w * 0.5 - i, h * 0.2], [w * 0.7, h * 0.3 + i]],
             "radius_px": w / 40, "strength": 1.0}]},
        "slider + stroke": {"focus": [w * 0.6, h * 0.5], "f_number": 0.5 + 0.1 * i, "strokes": [
            {"kind": "defocus", "points": [[w * 0.1, h * 0.35], [w * 0.3, h * 0.5]],
             "radius_px": w / 40, "strength": 1.0}]},
        "pilot stroke": {"strokes": [
            {"kind": "pilot", "points": [[x, y]], "radius_px": w / 60, "strength": 1.0},
            {"kind": "focus", "points": stroke, "radius_px": w / 40, "strength": 0.8}]},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="960x640", help="WIDTHxHEIGHT of the simulated stack")
    ap.add_argument("--slices", type=int, default=32)
    ap.add_argument("--repeat", type=int, default=10, help="edits of each kind and quality")
    ap.add_argument("--think-s", type=float, default=0.5,
                    help="pause between a stroke's preview and its final (the user's reach "
                    "for the button) in the 'stroke, previewed' row")
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "focusd-bench")
    args = ap.parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))

    stack = simulated_stack(args.cache, width, height, args.slices)
    root = Path(tempfile.mkdtemp(prefix="focusd-bench-http-"))
    config = load_config(None, ['http.listen="127.0.0.1:0"'], output_dir=root,
                         socket_path=root / "c.sock")
    server = HttpServer(OneStackBackend(stack, root), config)
    client = Loopback(server.start())
    try:
        t0 = time.perf_counter()
        info = client.json("POST", f"/api/jobs/{JOB}/session")
        prepare_s = time.perf_counter() - t0
        mps = width * height * args.slices / 1e6
        print(f"\nstack {width}x{height}x{args.slices} ({mps:.1f} Mpx-slices), preset "
              f"{info['preset']}, previews {info['preview_width']}x{info['preview_height']}; "
              f"session open (align + depth, once): {prepare_s:.2f} s\n")
        rows = []
        for quality in ("preview", "final"):
            client.json("POST", f"/api/jobs/{JOB}/render", {"quality": quality})  # warm-up
            for kind in edits(width, height, 0):
                server_s, trip_s, sizes = [], [], []
                for i in range(args.repeat):
                    body = {"quality": quality, **edits(width, height, i)[kind]}
                    if kind == "stroke, previewed" and quality == "final":
                        # the page's flow: the stroke's preview, then "Render final" a moment
                        # later (while the server spreads the stroke at full size)
                        client.json("POST", f"/api/jobs/{JOB}/render",
                                    {**body, "quality": "preview"})
                        time.sleep(args.think_s)
                    t0 = time.perf_counter()
                    doc = client.json("POST", f"/api/jobs/{JOB}/render", body)
                    status, image = client.call("GET", doc["image"])
                    trip_s.append(time.perf_counter() - t0)
                    assert status == 200 and image[:2] == b"\xff\xd8", status
                    server_s.append(doc["server_s"])
                    sizes.append(len(image))
                rows.append((kind, quality, f"{doc['width']}x{doc['height']}",
                             statistics.median(server_s), max(server_s),
                             statistics.median(trip_s), float(np.percentile(trip_s, 90)),
                             mps / statistics.median(server_s) if quality == "final" else None,
                             statistics.median(sizes) / 1024))
        goal = {"preview": 0.3, "final": 1.0}
        head = (f"{'edit':<16} {'quality':<8} {'size':>8} {'server med':>10} {'server max':>10} "
                f"{'trip med':>9} {'trip p90':>9} {'Mpx-sl/s':>9} {'JPEG KiB':>8} {'goal':>6}")
        print(head)
        print("-" * len(head))
        for kind, quality, size, smed, smax, tmed, tp90, rate, kib in rows:
            ok = "ok" if tp90 < goal[quality] else "MISS"
            print(f"{kind:<16} {quality:<8} {size:>8} {smed:>9.3f}s {smax:>9.3f}s {tmed:>8.3f}s "
                  f"{tp90:>8.3f}s {'' if rate is None else f'{rate:.0f}':>9} {kib:>8.0f} "
                  f"{ok:>6}")
        peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"\ngoal: round trip p90 < 0.3 s (preview), < 1 s (final); peak RSS {peak_mib:.0f} "
              f"MiB (stack {stack.nbytes / 2**20:.0f} MiB)")
    finally:
        client.conn.close()
        server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
