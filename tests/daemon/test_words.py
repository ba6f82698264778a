"""Issue 15 item 10: every bad input reads as what it is, in one line, with the exit code the
docs give."""

import errno
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from focusd.daemon.cli import main
from focusd.pipeline import io
from focusd.pipeline.errors import ImageIOError, StackError
from focusd.pipeline.stack import FocalStack, FrameInfo, read_stack, write_stack


def _stack(tmp_path):
    frames = np.random.default_rng(0).integers(0, 255, (3, 8, 8, 3), dtype=np.uint8)
    return write_stack(FocalStack(frames, [FrameInfo(lens_position_dpt=p) for p in (0.5, 1, 2)]),
                       tmp_path / "s")


def test_a_frame_that_is_a_fifo_or_a_directory_says_so(tmp_path):
    stack = _stack(tmp_path)
    frame = sorted(stack.glob("frame_*"))[1]
    frame.unlink()
    os.mkfifo(frame)
    with pytest.raises(StackError, match=r"is a FIFO \(named pipe\), not an image file"):
        read_stack(stack)
    frame.unlink()
    frame.mkdir()
    with pytest.raises(StackError, match="is a directory, not an image file"):
        read_stack(stack)


def test_a_stack_json_that_is_not_a_file_is_an_error(tmp_path):
    stack = _stack(tmp_path)
    (stack / "stack.json").unlink()
    (stack / "stack.json").mkdir()
    with pytest.raises(StackError, match="stack.json is a directory"):
        read_stack(stack)  # not silently read as a plain folder without its lens positions


def test_frames_outside_the_folder_or_named_twice_are_refused(tmp_path):
    stack = _stack(tmp_path)
    doc = json.loads((stack / "stack.json").read_text())
    first, second = doc["frames"][0]["file"], doc["frames"][1]["file"]
    outside = tmp_path / "elsewhere.png"
    (stack / second).rename(outside)
    (stack / second).symlink_to(outside)
    with pytest.raises(StackError, match="outside the stack folder"):
        read_stack(stack)
    (stack / second).unlink()
    doc["frames"][1]["file"] = first
    (stack / "stack.json").write_text(json.dumps(doc))
    with pytest.raises(StackError, match="are one file"):
        read_stack(stack)


def test_a_corrupt_png_is_one_line(tmp_path):
    bad = tmp_path / "bad.png"
    good = io.write_image(tmp_path / "good.png", np.zeros((8, 8, 3), np.uint8))
    bad.write_bytes(good.read_bytes()[:40] + b"\x00" * 40)
    with pytest.raises(ImageIOError) as exc:
        io.read_image(bad)
    assert "\n" not in str(exc.value) and str(bad) in str(exc.value)


def test_a_full_disk_names_the_file(tmp_path, monkeypatch):
    real_fdopen = os.fdopen

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(io.os, "fdopen", lambda fd, mode: Full(real_fdopen(fd, mode)))
    target = tmp_path / "job.json"
    with pytest.raises(ImageIOError, match=r"job\.json: cannot write \(No space left on device\)"):
        io.write_bytes_atomic(target, b"{}")
    assert not list(tmp_path.iterdir())  # no temporary left


def test_a_set_error_names_set_not_a_default_file(tmp_path, capsys):
    code = main(["run", "--check", "--output", str(tmp_path), "--set", "sweep.slices=1"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("focusd run: error: --set: sweep.slices") and \
        "<default config>" not in err, err


def test_a_short_token_file_is_a_configuration_error(tmp_path):
    (tmp_path / "token").write_text("short\n")
    done = subprocess.run(
        [sys.executable, "-m", "focusd.daemon.cli", "run", "--output", str(tmp_path / "out"),
         "--socket", str(tmp_path / "c.sock"), "--http", "127.0.0.1:0",
         "--set", f'http.token_file="{tmp_path / "token"}"'],
        capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert "shorter than 16" in done.stderr.strip().splitlines()[-1]


def test_status_link_of_a_wildcard_bind_names_this_machine():
    from focusd.daemon.commands.status import _reachable

    assert _reachable("http://0.0.0.0:8080/") == f"http://{socket.gethostname()}:8080/"
    assert _reachable("http://127.0.0.1:8080/") == "http://127.0.0.1:8080/"


def test_a_socket_without_permission_says_so(tmp_path, monkeypatch):
    from focusd.daemon import control

    def denied(self, address):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(control.socket.socket, "connect", denied)
    with pytest.raises(control.ControlError, match="permission denied.*group"):
        control.request(tmp_path / "c.sock", {"cmd": "status"})


def test_delete_is_not_told_its_post_body_is_wrong(tmp_path):
    import http.client

    pytest.importorskip("aiohttp", reason="the web interface needs aiohttp")
    from focusd.daemon.config import load_config
    from focusd.daemon.web.server import HttpServer

    class Backend:
        def status(self):
            return {"ok": True}

        def load_stack(self, job_id):
            raise KeyError(job_id)

    config = load_config(None, ['http.listen="127.0.0.1:0"'], output_dir=tmp_path,
                         socket_path=tmp_path / "c.sock")
    server = HttpServer(Backend(), config)
    host, port = server.start().split("//")[1].rstrip("/").rsplit(":", 1)
    try:
        conn = http.client.HTTPConnection(host, int(port), timeout=10)
        conn.request("DELETE", "/api/jobs/20261213-000000-0001",
                     headers={"Authorization": f"Bearer {server.token}"})
        resp = conn.getresponse()
        body = resp.read().decode()
        assert resp.status in (404, 405) and "POST bodies" not in body, (resp.status, body)
    finally:
        server.stop()
