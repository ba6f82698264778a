"""``focusd bench``: a tiny grid end to end (CSV, summary, Pareto plot), and the library parts
with known answers (Pareto front, SSIM)."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from focusd.daemon import bench
from focusd.daemon.cli import main
from focusd.pipeline import io


def test_pareto_front_known_answer():
    # (time, quality): 0 and 2 and 4 are the front; 1 is slower and worse than 0; 3 loses to 2
    points = [(1.0, 30.0), (2.0, 29.0), (3.0, 35.0), (4.0, 34.0), (5.0, 36.0), (6.0, float("nan"))]
    assert bench.pareto_front(points) == [0, 2, 4]
    # ties: an equal point does not dominate
    assert bench.pareto_front([(1.0, 1.0), (1.0, 1.0)]) == [0, 1]


def test_ssim_known_values():
    rng = np.random.default_rng(0)
    a = rng.random((40, 50, 3)).astype(np.float32)
    np.testing.assert_allclose(bench.ssim(a, a), 1.0, atol=1e-5)
    noisy = np.clip(a + rng.normal(0, 0.2, a.shape).astype(np.float32), 0, 1)
    assert 0.0 < float(bench.ssim(a, noisy).mean()) < 0.9
    # agrees with scikit-image's reference implementation (Gaussian weights, sigma 1.5)
    metrics = pytest.importorskip("skimage.metrics")
    import cv2

    ga = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)
    gn = cv2.cvtColor(noisy, cv2.COLOR_RGB2GRAY)
    ref = metrics.structural_similarity(
        ga, gn, data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )
    assert abs(float(bench.ssim(a, noisy)[5:-5, 5:-5].mean()) - ref) < 0.03


def test_configurations_change_one_knob_each():
    full = bench.configurations("full")
    labels = [c.label for c in full]
    assert len(labels) == len(set(labels))
    assert {"preview", "balanced", "best"} <= set(labels)
    assert len(bench.configurations("tiny")) == 3
    with pytest.raises(bench.BenchError):
        bench.configurations("huge")


def test_bench_tiny_end_to_end(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(
        [
            "bench",
            "--scenes", "occluder",
            "--sizes", "96x64x6",
            "--configs", "tiny",
            "--repeats", "1",
            "-o", str(out),
            "--cache", str(tmp_path / "cache"),
        ]
    )
    assert rc == 0
    rows = list(csv.DictReader((out / "bench.csv").open()))
    ours = [r for r in rows if not r["config"].startswith(("peer", "floor"))]
    assert [r["config"] for r in ours] == ["preview", "halo off", "balanced"]
    (floor,) = [r for r in rows if r["config"] == "floor: naive argmax"]
    for r in ours:
        assert r["stack"] == "96x64x6" and r["scenario"] == "occluder"
        t = float(r["t_total_s"])
        assert t > 0 and math.isfinite(t)
        parts = sum(float(r[k]) for k in ("t_align_s", "t_depth_s", "t_halo_s", "t_composite_s"))
        assert parts <= t * 1.01
        # above the naive floor on the same stack (measured: 46.6-46.8 against 44.7 dB), and
        # depth nearer the truth than a constant map (measured 0.94-1.18 slices; constant 1.58)
        assert float(floor["psnr_db"]) + 1.0 < float(r["psnr_db"]) < 60.0
        assert 0.5 < float(r["ssim"]) <= 1.0
        assert float(r["depth_rmse_slices"]) < 1.3
        assert float(r["peak_mb"]) > 0
    balanced = ours[2]
    assert balanced["halo_violations"] == "0"  # the halo-free map passes the checker
    assert ours[1]["halo_violations"] == ""  # not checked without halo correction
    summary = list(csv.DictReader((out / "summary.csv").open()))
    assert {s["config"] for s in summary} >= {"preview", "halo off", "balanced"}
    assert any(s["pareto"] == "True" for s in summary)
    img, _ = io.read_image(out / "pareto.png")
    assert img.shape[2] == 3 and img.dtype == np.uint8 and img.min() < 100  # something drawn
    printed = capsys.readouterr().out
    assert "pareto.png" in printed and "balanced" in printed


def test_bench_rejects_bad_arguments(tmp_path):
    assert main(["bench", "--scenes", "nowhere", "-o", str(tmp_path)]) == 2
    assert main(["bench", "--sizes", "96x64", "-o", str(tmp_path)]) == 2


def test_bench_recorded_scene_scores_the_floor_and_focusd(tmp_path, capsys):
    """A recorded scene in the independent layout, made from the simulator: the floor, focusd
    with halo on and off are scored against its truth (the scorer's crop and geometry)."""
    import json

    from focusd.pipeline.stack import write_stack

    ss = bench.simulate(bench.SCENARIOS["occluder"], 96, 64, 6, cache=tmp_path / "cache")
    scene = tmp_path / "scene"
    write_stack(ss.to_focal_stack(), scene / "stack")
    truth = bench._truth(ss)
    (scene / "truth").mkdir()
    io.write_image(scene / "truth" / "allfocus.png", np.round(truth.image * 65535).astype(np.uint16))
    io.write_image(scene / "truth" / "band.png", truth.band.astype(np.uint8) * 255)
    ref = ss.frames.shape[0] // 2
    (scene / "truth" / "truth.json").write_text(
        json.dumps({"geometries": {str(ref): {"allfocus": "allfocus.png", "band": "band.png"}}}))
    assert main(["bench", "--recorded", str(scene), "-o", str(tmp_path / "out")]) == 0
    rows = {r["method"]: r for r in csv.DictReader((tmp_path / "out" / "recorded.csv").open())}
    assert {"floor: naive argmax", "focusd", "focusd, halo off"} <= set(rows)
    for r in rows.values():
        assert r["geometry"] == f"slice_{ref}" and 20.0 < float(r["psnr_db"]) < 60.0
    assert float(rows["focusd"]["psnr_db"]) > float(rows["floor: naive argmax"]["psnr_db"])
    assert main(["bench", "--recorded", str(tmp_path), "-o", str(tmp_path / "out")]) == 2


def test_a_failing_peer_is_reported_with_its_error(tmp_path, monkeypatch):
    """An installed enfuse that fails says so (with its stderr), not "not installed"."""
    fake = tmp_path / "enfuse"
    fake.write_text("#!/bin/sh\necho 'enfuse: cannot open TIFF' >&2\nexit 3\n")
    fake.chmod(0o755)
    monkeypatch.setattr(bench.shutil, "which", lambda name: str(fake) if name == "enfuse" else None)
    ss = bench.simulate(bench.SCENARIOS["occluder"], 48, 32, 3, cache=tmp_path / "cache")
    with pytest.raises(bench.PeerError, match=r"exit 3\).*cannot open TIFF"):
        bench.run_enfuse(ss)
    said = []
    bench.run_bench(["occluder"], width=48, height=32, slices=3, configs=bench.configurations("tiny")[:1],
                    cache=tmp_path / "cache", progress=said.append, check_halo=False)
    assert any("enfuse failed (exit 3)" in line and "cannot open TIFF" in line for line in said), said


def test_bench_shows_scene_k_of_n_on_a_terminal(tmp_path, monkeypatch, capsys):
    """Issue 17 item 2: the bench draws scene k of n with elapsed and an estimate on a
    terminal, its result lines above the bar; nothing with --quiet."""
    import io as stdio

    from focusd.daemon.commands import progress as progress_mod

    class Tty(stdio.StringIO):
        def isatty(self):
            return True

    drawn = {}
    real = progress_mod.Progress.__init__

    def on_a_terminal(self, label, *, quiet=False, stream=None, min_interval_s=0.1):
        drawn[quiet] = Tty()
        real(self, label, quiet=quiet, stream=drawn[quiet], min_interval_s=0.0)

    monkeypatch.setattr(progress_mod.Progress, "__init__", on_a_terminal)
    args = ["bench", "--scenes", "occluder,layers", "--sizes", "96x64x6", "--configs", "tiny",
            "--repeats", "1", "--no-peers", "--no-halo-check", "--cache", str(tmp_path / "cache")]
    assert main([*args, "-o", str(tmp_path / "a")]) == 0
    bar = drawn[False].getvalue()
    assert "focusd bench: scenes" in bar and "1/2" in bar and "2/2" in bar and "<" in bar
    assert "balanced" in capsys.readouterr().out  # the result lines still reach stdout
    assert main([*args, "-o", str(tmp_path / "b"), "--quiet"]) == 0
    assert drawn[True].getvalue() == ""
