"""Hostile input (issue 15 items 7-8): deeply nested JSON anywhere focusd reads it, an
oversized HTTP header, a --debug-dir that is a file: each refused in one line (no
RecursionError, no empty reply, no 500, no traceback)."""

import json
import socket

import numpy as np
import pytest

from focusd.daemon.cli import main
from focusd.daemon.control import ControlServer
from focusd.pipeline.stack import FocalStack, FrameInfo, write_stack

NESTED = "[" * 3000 + "]" * 3000


def test_stack_json(tmp_path, capsys):
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    stack = write_stack(FocalStack(frames, [FrameInfo(lens_position_dpt=p) for p in (1.0, 2.0)]),
                        tmp_path / "s")
    doc = json.loads((stack / "stack.json").read_text())
    doc["extra"] = json.loads("[" * 50 + "]" * 50)  # deep enough to be odd, still accepted
    text = json.dumps(doc)
    (stack / "stack.json").write_text(text[:-1] + ', "deep": ' + NESTED + "}")
    assert main(["info", str(stack)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nested deeper than 64 levels" in err and "Recursion" not in err


def test_markup_file(tmp_path, capsys):
    from focusd.pipeline.freeform import StrokeError, load_strokes

    path = tmp_path / "m.json"
    path.write_text(NESTED)
    with pytest.raises(StrokeError, match="nested deeper than 64 levels"):
        load_strokes(path, shape=(8, 8))


def test_control_request_gets_an_error_reply(tmp_path):
    srv = ControlServer(tmp_path / "c.sock", lambda req: {"ok": True, "final": True},
                        max_request_bytes=16384)
    srv.start()
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5)
            s.connect(str(srv.path))
            s.sendall(NESTED.encode() + b"\n")
            reply = json.loads(s.makefile("rb").readline())
        assert reply["ok"] is False and "nested deeper than 64 levels" in reply["error"]
    finally:
        srv.stop()


class _Backend:
    def status(self):
        return {"ok": True, "state": "idle"}

    def job(self, job_id):
        return {"ok": True, "job": job_id, "state": "done"}

    def editable(self, job_id):
        return True

    def load_stack(self, job_id):
        raise AssertionError("never loaded: the body is refused first")


def test_http_body_is_a_400(tmp_path):
    import http.client

    pytest.importorskip("aiohttp", reason="the web interface needs aiohttp")
    from focusd.daemon.config import load_config
    from focusd.daemon.web.server import HttpServer

    config = load_config(None, ['http.listen="127.0.0.1:0"'], output_dir=tmp_path,
                         socket_path=tmp_path / "c.sock")
    server = HttpServer(_Backend(), config)
    host, port = server.start().split("//")[1].rstrip("/").rsplit(":", 1)
    try:
        conn = http.client.HTTPConnection(host, int(port), timeout=10)
        conn.request("POST", "/api/jobs/20261213-000000-0001/render", body=NESTED.encode(),
                     headers={"Content-Type": "application/json", "Host": f"{host}:{port}",
                              "Authorization": f"Bearer {server.token}"})
        resp = conn.getresponse()
        doc = json.loads(resp.read())
        assert resp.status == 400 and "nested deeper than 64 levels" in doc["error"], doc
    finally:
        server.stop()


def test_an_oversized_header_is_one_log_line(tmp_path, caplog):
    """Issue 15 item 8: a header over 8190 bytes is a 400 and one warning, not a traceback."""
    import logging

    pytest.importorskip("aiohttp", reason="the web interface needs aiohttp")
    from focusd.daemon.config import load_config
    from focusd.daemon.web.server import HttpServer

    config = load_config(None, ['http.listen="127.0.0.1:0"'], output_dir=tmp_path,
                         socket_path=tmp_path / "c.sock")
    server = HttpServer(_Backend(), config)
    host, port = server.start().split("//")[1].rstrip("/").rsplit(":", 1)
    try:
        with caplog.at_level(logging.INFO):
            s = socket.create_connection((host, int(port)), timeout=5)
            s.sendall(b"GET /api/status HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 9000 + b"\r\n\r\n")
            assert s.recv(64).startswith(b"HTTP/1.0 400")
            s.close()
            import time

            time.sleep(0.3)
        records = [r for r in caplog.records if r.name == "aiohttp.server"]
        assert records and all(r.exc_info is None and "\n" not in r.getMessage() for r in records)
        assert "malformed request" in records[0].getMessage()
    finally:
        server.stop()


def test_debug_dir_that_is_a_file_is_refused_before_anything_is_written(tmp_path, capsys):
    from focusd.drivers.sim.render import simulate_stack
    from focusd.drivers.sim.scene import SimOptics, make_scene

    opt = SimOptics(28.0, 4.0, 22.3 / 48, 48, 32, 0.0, 2.5)
    ss = simulate_stack(make_scene("occluder"), opt, np.linspace(0, 2.5, 3), seed=1)
    stack = write_stack(ss.to_focal_stack(), tmp_path / "s")
    (tmp_path / "debug").write_text("not a folder")
    code = main(["composite", str(stack), "-o", str(tmp_path / "aif.png"),
                 "--debug-dir", str(tmp_path / "debug")])
    err = capsys.readouterr().err
    assert code == 2 and "--debug-dir" in err and "not a folder" in err and "Traceback" not in err
    assert not (tmp_path / "aif.png").exists()
