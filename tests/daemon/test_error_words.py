"""One pipeline error, two front ends: the command line names its flags, the web API its JSON
fields (and never a command-line flag)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from focusd.daemon.cli import main

W, H, Z = 96, 64, 5


@pytest.fixture(scope="module")
def frames():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene

    opt = scene.SimOptics(28.0, 1.4, 22.3 / W, W, H, 0.0, 2.5)
    return render.simulate_stack(scene.make_scene("occluder"), opt, np.linspace(0, 2.5, Z),
                                 seed=3).frames


def test_the_command_line_names_the_flags(frames, as_plain_folder, tmp_path, capsys):
    plain = as_plain_folder(frames)
    argv = ["composite", str(plain), "-o", str(tmp_path / "r.png"), "--mode", "reduced",
            "--k", "1"]
    # a focus distance on a folder without lens positions
    assert main([*argv, "--focus-dpt", "1"]) == 1
    err = capsys.readouterr().err
    assert "--lens-positions-dpt" in err and "--focus-slice" in err and "--focus-dpt" in err
    assert "lens_positions_dpt" not in err and "focus_index" not in err
    # a slice outside the stack
    assert main([*argv, "--focus-slice", str(Z + 2)]) == 1
    err = capsys.readouterr().err
    assert f"--focus-slice must be a slice number in 0..{Z - 1}" in err
    # a malformed flag value, parsed by the command line itself
    assert main(["info", str(plain), "--lens-positions-dpt", "1,x"]) == 1
    assert "--lens-positions-dpt must be comma-separated numbers" in capsys.readouterr().err


class _Backend:
    """Just enough of the daemon for the web API to edit one stack without optics."""

    JOB = "20260101-120000-0001"

    def __init__(self, stack):
        self.stack = stack

    def job(self, job_id):
        return {"job": job_id, "status": "ok"}

    def editable(self, job_id):
        return job_id == self.JOB

    def load_stack(self, job_id):
        return self.stack


def test_the_web_api_names_the_request_fields(frames):
    pytest.importorskip("aiohttp", reason="the web interface needs aiohttp")
    from aiohttp.test_utils import TestClient, TestServer

    from focusd.daemon.config import load_config
    from focusd.daemon.web.server import create_app
    from focusd.pipeline.stack import FocalStack, FrameInfo

    stack = FocalStack(frames, [FrameInfo() for _ in frames])
    cfg = load_config(None, []).http

    async def run():
        app = create_app(_Backend(stack), cfg, token=None)
        async with TestClient(TestServer(app)) as client:
            job = _Backend.JOB
            # a focus distance on a stack without lens positions: the pipeline's error
            reply = await client.post(f"/api/jobs/{job}/render", json={"focus_dpt": 1.0})
            distance = await reply.json()
            assert reply.status == 400, distance
            # f_number (the virtual camera's) on a stack without optics
            reply = await client.post(f"/api/jobs/{job}/render",
                                      json={"focus": [40, 30], "f_number": 1.0})
            aperture = await reply.json()
            assert reply.status == 400, aperture
            return distance["error"], aperture["error"]

    distance, aperture = asyncio.run(run())
    assert "focus_dpt" in distance and "lens_position_dpt" in distance
    assert "(focus)" in distance and "focus_index" not in distance
    assert "with f_number needs optics" in aperture and "f_number_virtual" not in aperture
    assert "camera.focal_length_mm" in aperture
    for message in (distance, aperture):
        assert "--" not in message, message
