"""``focusd replay``: the daemon's processing path on recorded stacks and plain folders."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from focusd.daemon import cli
from focusd.daemon.output_images import encode_for, value_scale
from focusd.daemon.worker import ProcessingSpec
from focusd.pipeline.io import read_image, to_srgb8
from focusd.pipeline.stack import read_stack, write_stack

REPO = Path(__file__).resolve().parents[2]
STACKS = REPO / ".." / "shared" / "data" / "stacks"
GOLDEN = REPO / "tests" / "data" / "replay_golden_layers.json"


def _jobs(out: Path) -> list[Path]:
    return sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith("."))


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / mse))


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """The 'layers' scene (cut-outs at 1.67, 1.0, 0.62 dpt, background 0.29 dpt) through a
    fast 28 mm f/1.4 lens, 12 slices 0.2..2.0 dpt, with its ground truth."""
    from focusd.drivers.sim import render, scene

    optics = dataclasses.replace(scene.SimOptics.preset("dslr", width=240, height=160),
                                 f_number=1.4)
    sim = render.simulate_stack(scene.make_scene("layers"), optics,
                                list(np.linspace(0.2, 2.0, 12)), seed=1)
    folder = tmp_path_factory.mktemp("sim") / "layers"
    write_stack(sim.to_focal_stack(), folder)
    return sim, folder


def _thumb(image: np.ndarray, factor: int = 8) -> np.ndarray:
    """Block means ``factor`` x ``factor`` (H/f, W/f, C) float64: a small golden of a picture."""
    h, w = (image.shape[0] // factor) * factor, (image.shape[1] // factor) * factor
    image = image[:h, :w].reshape(h // factor, factor, w // factor, factor, -1)
    return image.astype(np.float64).mean(axis=(1, 3))


def _golden_json(doc: dict) -> str:
    """JSON with one thumbnail row per line (reviewable diffs)."""
    lines = []
    for key, value in doc.items():
        if isinstance(value, list):
            rows = ",\n".join(f"  {json.dumps(row)}" for row in value)
            lines.append(f" {json.dumps(key)}: [\n{rows}\n ]")
        else:
            lines.append(f" {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def test_known_answer_simulated_stack(simulated, tmp_path):
    """Ground truth (the simulator's depth and pinhole image) AND a committed golden result
    (tests/data/replay_golden_layers.json): a change of the pipeline's output on this stack
    beyond numerical noise breaks it. Regenerate after an intended change with
    ``FOCUSD_UPDATE_GOLDEN=1 pytest tests/daemon/test_replay.py -k known_answer`` and say why
    in the commit."""
    sim, folder = simulated
    out = tmp_path / "out"
    assert cli.main(["replay", str(folder), "-o", str(out)]) == 0
    (job,) = _jobs(out)
    doc = json.loads((job / "job.json").read_text())
    assert doc["status"] == "ok" and doc["trigger"] == "replay"

    depth, meta = read_image(job / "depth.exr")
    assert meta["units"] == "dpt" and meta["job"] == job.name
    err = np.abs(depth[..., 0] - sim.depth_dpt)
    # against the truth: median 0.086 dpt, 84% within 0.15 dpt (golden below)
    assert np.median(err) < 0.15
    assert np.mean(err < 0.15) > 0.65

    allfocus, meta = read_image(job / "allfocus.tif")
    assert meta["kind"] == "allfocus" and meta["lens_positions_dpt"][-1] == pytest.approx(2.0)
    truth = to_srgb8(sim.allinfocus)
    composite_psnr = _psnr(allfocus / 257.0, truth)
    best_slice_psnr = max(_psnr(f, truth) for f in sim.frames)
    # 39.6 dB against the pinhole truth (38.2 when such sweeps were blended; golden below),
    # 11.7 dB better than the best single slice (27.8)
    assert composite_psnr > 30.0
    assert composite_psnr > best_slice_psnr + 6.0

    figures = {
        "composite_psnr_db": round(composite_psnr, 3),
        "best_slice_psnr_db": round(best_slice_psnr, 3),
        "depth_median_abs_err_dpt": round(float(np.median(err)), 4),
        "depth_fraction_within_0.15_dpt": round(float(np.mean(err < 0.15)), 4),
        "allfocus_thumb_8x": np.round(_thumb(allfocus / 257.0), 2).tolist(),
        "depth_thumb_8x_dpt": np.round(_thumb(depth)[..., 0], 4).tolist(),
    }
    if os.environ.get("FOCUSD_UPDATE_GOLDEN"):
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(_golden_json({
            "what": "focusd replay (default config) of the simulated 'layers' stack of "
                    "tests/daemon/test_replay.py::simulated; thumbnails are 8x8 block means "
                    "of allfocus.tif (8-bit scale) and depth.exr (dpt)",
            **figures}))
    golden = json.loads(GOLDEN.read_text())
    # Tolerances: numerical noise is far below them; switching halo correction off moves the
    # PSNR by 0.57 dB and a thumbnail block by 11 levels, the preview depth by 0.67 dpt.
    assert figures["composite_psnr_db"] == pytest.approx(golden["composite_psnr_db"], abs=0.25)
    assert figures["best_slice_psnr_db"] == pytest.approx(golden["best_slice_psnr_db"], abs=0.01)
    assert figures["depth_median_abs_err_dpt"] == pytest.approx(
        golden["depth_median_abs_err_dpt"], abs=0.01)
    assert figures["depth_fraction_within_0.15_dpt"] == pytest.approx(
        golden["depth_fraction_within_0.15_dpt"], abs=0.02)
    thumb_diff = np.abs(np.array(figures["allfocus_thumb_8x"]) - golden["allfocus_thumb_8x"])
    assert thumb_diff.max() <= 3.0 and thumb_diff.mean() <= 0.1, (thumb_diff.max(),
                                                                   thumb_diff.mean())
    depth_diff = np.abs(np.array(figures["depth_thumb_8x_dpt"]) - golden["depth_thumb_8x_dpt"])
    assert depth_diff.max() <= 0.05, depth_diff.max()


def test_replay_reproduces_the_pipeline_exactly(simulated, tmp_path):
    """The job folder holds exactly what the pipeline computes for that stack."""
    from focusd.pipeline.process import PreparedStack

    _sim, folder = simulated
    out = tmp_path / "out"
    assert cli.main(["replay", str(folder), "-o", str(out), "--set",
                     'outputs.allfocus_formats=["tiff", "exr"]']) == 0
    (job,) = _jobs(out)
    stack = read_stack(folder)
    direct = PreparedStack(stack, preset=ProcessingSpec().preset).composite(mode="allfocus")
    scale = value_scale(stack.frames.dtype)
    tif, _ = read_image(job / "allfocus.tif")
    np.testing.assert_array_equal(tif, encode_for("tiff", direct.image, stack.color, scale))
    exr, _ = read_image(job / "allfocus.exr")
    np.testing.assert_allclose(exr, encode_for("exr", direct.image, stack.color, scale),
                               rtol=0, atol=1e-6)


def _slices(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.name.startswith("slice_") and p.is_file())


def test_every_shared_stack_replays_into_valid_job_folders(tmp_path):
    """``focusd replay --workers 2`` over every stack in ../shared/data/stacks (10 stacks, up to
    1920x1080x28 and 2048x1536x10; ~15 s on 2 cores with the default preset)."""
    if not STACKS.is_dir():
        pytest.skip(f"shared stacks not found under {STACKS}")
    folders = sorted(p for p in STACKS.iterdir() if p.is_dir() and _slices(p))
    if not folders:
        pytest.skip(f"no stack folders (slice_*) under {STACKS}")
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "focusd.daemon.cli", "replay", *map(str, folders), "-o", str(out),
         "--workers", "2"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    jobs = _jobs(out)
    assert len(jobs) == len(folders)
    by_source = {}
    for job in jobs:
        doc = json.loads((job / "job.json").read_text())
        by_source[Path(doc["source"]).name] = (job, doc)
    assert sorted(by_source) == sorted(f.name for f in folders)
    for folder in folders:
        job, doc = by_source[folder.name]
        assert doc["status"] == "ok" and not doc["errors"], (folder.name, doc["errors"])
        slices = _slices(folder)
        height, width = read_image(slices[0])[0].shape[:2]
        assert doc["stack"]["frames"] == len(slices), folder.name
        allfocus = [f for f in doc["files"] if f.startswith("allfocus.")]
        assert allfocus, (folder.name, doc["files"])
        for name in allfocus:
            pixels, meta = read_image(job / name)
            assert pixels.shape[:2] == (height, width), (folder.name, name, pixels.shape)
            assert pixels.shape[2] in (1, 3) and np.ptp(pixels) > 0, (folder.name, name)
            assert meta["job"] == job.name and meta["kind"] == "allfocus"
            assert meta["software"].startswith("focusd ") and meta["source"].endswith(folder.name)
            assert meta["slices"] == len(slices)
            settings = meta["settings"]
            assert settings["pipeline_version"].startswith("focusd-pipeline/")
            assert settings["units"] in ("dpt", "slice_index"), (folder.name, settings["units"])
            if settings["units"] == "dpt":
                assert len(meta["lens_positions_dpt"]) == len(slices)
            else:  # no optics in a plain folder: depths are slice indices
                assert meta["lens_positions_dpt"] is None
        depth, meta = read_image(job / "depth.exr")
        assert depth.dtype == np.float32 and depth.shape[:2] == (height, width), folder.name
        assert meta["kind"] == "depth" and meta["units"] == settings["units"], folder.name
        assert np.isfinite(depth).all()
        if meta["units"] == "slice_index":
            assert 0.0 <= float(depth.min()) and float(depth.max()) <= len(slices) - 1
            # a real scene spans depths: the map is not one slice everywhere
            assert float(np.ptp(depth)) >= 1.0, folder.name


def test_a_folder_without_slices_fails_its_job_only(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "out"
    assert cli.main(["replay", str(empty), "-o", str(out)]) == 1
    (job,) = _jobs(out)
    doc = json.loads((job / "job.json").read_text())
    assert doc["status"] == "failed" and doc["errors"][0]["type"] == "StackError"
    assert "empty" in doc["errors"][0]["message"]
