"""Issue 15 item 7: deeply nested JSON anywhere focusd reads it is refused in one line (no
RecursionError, no empty reply, no 500)."""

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
    from focusd.daemon.http import HttpServer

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
