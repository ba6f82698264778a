"""Issue 15 item 9: one validation for `run --check`, `run` and the web API, so that nothing
`--check` accepts fails later, and out-of-range requests are refused at the door."""

import subprocess
import sys

import pytest

from focusd.daemon.web.editor import EditError, RenderRequest
from focusd.pipeline.errors import StackError
from focusd.pipeline.process import check_reduced_request


def _check(tmp_path, *sets):
    args = [sys.executable, "-m", "focusd.daemon.cli", "run", "--check", "--output",
            str(tmp_path / "out"), "--socket", str(tmp_path / "c.sock")]
    for s in sets:
        args += ["--set", s]
    return subprocess.run(args, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(("option", "message"), [
    ('camera.options={sensor={samples=2}}', "samples must be an integer in 4..4096"),
    ('camera.options={bogus=1}', "bogus"),
    ('camera.options={size=[0, 0]}', "at least 2x2"),
    ('camera.options={size=[100000, 100000]}', "larger than 16384"),
    ('camera.options={scene="nowhere"}', "unknown scene"),
    ('triggers.socket_mode="0777"', "every user on the machine"),
    ('processing.reduced=[{name="x", focus_dpt=1.0, k=-1}]', "k (flip factor) must be in"),
    ('processing.reduced=[{name="x", focus_dpt=1.0, f_number=1e-300}]', "f_number must be in"),
])
def test_check_refuses_what_run_would(tmp_path, option, message):
    done = _check(tmp_path, option)
    assert done.returncode == 2, done.stdout + done.stderr
    err = done.stderr.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in done.stderr, err


def test_check_accepts_the_default_and_prints_it(tmp_path):
    done = _check(tmp_path)
    assert done.returncode == 0, done.stderr
    assert '"driver": "sim"' in done.stdout


@pytest.mark.parametrize("fields", [{"k": -1}, {"k": 1e300}, {"f_number": 1e-300},
                                    {"f_number": 1e9}, {"k": float("nan")}])
def test_render_requests_out_of_range_are_refused(fields):
    with pytest.raises(EditError, match="must be"):
        RenderRequest.from_json({"quality": "preview", "focus_dpt": 1.0, **fields})


def test_the_pipeline_applies_the_same_bounds():
    check_reduced_request(k=1.0)
    check_reduced_request(k=-0.5)
    check_reduced_request(f_number_virtual=float("inf"))
    for kw in ({"k": -1.0}, {"k": 101.0}, {"f_number_virtual": 0.01}, {"f_number_virtual": -2}):
        with pytest.raises(StackError):
            check_reduced_request(**kw)
