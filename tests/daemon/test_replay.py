"""``focusd replay``: the daemon's processing path on recorded stacks and plain folders."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from focusd.daemon import cli
from focusd.daemon.worker import ProcessingSpec, encode_for, value_scale
from focusd.pipeline.io import read_image, to_srgb8
from focusd.pipeline.stack import read_stack, write_stack

REPO = Path(__file__).resolve().parents[2]
STACKS = REPO / ".." / "shared" / "data" / "stacks"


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


def test_known_answer_simulated_stack(simulated, tmp_path):
    sim, folder = simulated
    out = tmp_path / "out"
    assert cli.main(["replay", str(folder), "-o", str(out)]) == 0
    (job,) = _jobs(out)
    doc = json.loads((job / "job.json").read_text())
    assert doc["status"] == "ok" and doc["trigger"] == "replay"

    depth, meta = read_image(job / "depth.exr")
    assert meta["units"] == "dpt" and meta["job"] == job.name
    err = np.abs(depth[..., 0] - sim.depth_dpt)
    # golden figures measured when this test was written: median 0.086 dpt, 77% within 0.15
    assert np.median(err) < 0.15
    assert np.mean(err < 0.15) > 0.65

    allfocus, meta = read_image(job / "allfocus.tif")
    assert meta["kind"] == "allfocus" and meta["lens_positions_dpt"][-1] == pytest.approx(2.0)
    truth = to_srgb8(sim.allinfocus)
    composite_psnr = _psnr(allfocus / 257.0, truth)
    best_slice_psnr = max(_psnr(f, truth) for f in sim.frames)
    # golden: 32.8 dB against the pinhole truth, 8.5 dB better than the best single slice (24.3)
    assert composite_psnr > 30.0
    assert composite_psnr > best_slice_psnr + 6.0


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


def test_real_stacks_in_parallel(tmp_path):
    names = ["beetle-chimpstackr-10", "room-ricci-6"]
    if not all((STACKS / n).is_dir() for n in names):
        pytest.skip(f"shared stacks not found under {STACKS}")
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "out"
    code = cli.main(["replay", *(str(STACKS / n) for n in names), str(empty), "-o", str(out),
                     "--workers", "2", "--set", 'processing.preset="preview"'])
    assert code == 1, "one of the three is not a stack"
    jobs = _jobs(out)
    assert len(jobs) == 3
    by_source = {}
    for job in jobs:
        doc = json.loads((job / "job.json").read_text())
        by_source[Path(doc["source"]).name] = (job, doc)
    job, doc = by_source["empty"]
    assert doc["status"] == "failed" and doc["errors"][0]["type"] == "StackError"
    for name in names:
        job, doc = by_source[name]
        assert doc["status"] == "ok", doc["errors"]
        for file in ("allfocus.jpg", "allfocus.tif", "depth.exr", "depth.png"):
            pixels, meta = read_image(job / file)
            assert meta["job"] == job.name and meta["source"].endswith(name)
            assert meta["settings"]["preset"] == "preview"
        height, width = read_image(STACKS / name / sorted(
            p.name for p in (STACKS / name).iterdir() if p.name.startswith("slice_"))[0])[0].shape[:2]
        assert read_image(job / "allfocus.jpg")[0].shape[:2] == (height, width)
        depth, meta = read_image(job / "depth.exr")
        assert meta["units"] == "slice_index"  # no optics in a plain folder
        assert 0.0 <= float(depth.min()) and float(depth.max()) <= doc["stack"]["frames"] - 1
