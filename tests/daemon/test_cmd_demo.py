"""`focusd demo` runs the whole path on the simulator and reports figures against truth."""

from __future__ import annotations

import re

import numpy as np

from focusd.daemon.cli import main
from focusd.pipeline.io import read_image
from focusd.pipeline.stack import read_stack


def test_demo_writes_everything_and_beats_the_best_slice(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--size", "192x128", "--slices", "8",
                 "--figure", str(tmp_path / "fig.png")]) == 0
    text = capsys.readouterr().out
    for name in ("allfocus.png", "allfocus.tif", "allfocus_nohalo.png", "reduced.png", "depth.exr",
                 "depth.png", "contact_sheet.png"):
        assert (out / name).is_file(), name
    assert read_stack(out / "sim" / "stack").shape == (8, 128, 192, 3)
    depth, meta = read_image(out / "depth.exr")
    assert meta["units"] == "dpt" and depth.dtype == np.float32
    aif, meta = read_image(out / "allfocus.tif")
    assert aif.dtype == np.uint16 and meta["reference_slice"] == 4  # the middle of 8 slices
    assert read_image(tmp_path / "fig.png")[0].shape[1] > 4 * 192
    psnr = {m.group(1).strip(): float(m.group(2))
            for m in re.finditer(r"^\s+(best single slice \(\d+\)|allfocus)\s+([\d.]+)", text, re.M)}
    best_slice = next(v for k, v in psnr.items() if k.startswith("best single"))
    assert psnr["allfocus"] > best_slice + 1.0, text


def test_demo_refuses_to_overwrite(tmp_path, capsys):
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "keep.txt").write_text("mine")
    assert main(["demo", "-o", str(tmp_path / "d")]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "d" / "keep.txt").read_text() == "mine"
