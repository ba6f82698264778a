import cv2
import numpy as np
import pytest

from focusd.daemon.cli import main
from focusd.daemon.commands import composite as cmd_composite
from focusd.pipeline import io
from focusd.pipeline.stack import write_stack

W, H, Z = 128, 96, 7


@pytest.fixture(scope="module")
def sim():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene
    opt = scene.SimOptics(28.0, 1.4, 22.3 / W, W, H, 0.0, 2.5)
    return render.simulate_stack(scene.make_scene("occluder"), opt, np.linspace(0, 2.5, Z), seed=2)


@pytest.fixture(scope="module")
def recorded(sim, tmp_path_factory):
    return write_stack(sim.to_focal_stack(), tmp_path_factory.mktemp("rec") / "stack")


@pytest.fixture(scope="module")
def plain(sim, as_plain_folder):
    return as_plain_folder(sim.frames)


def test_allfocus_png_with_depth_and_metadata(sim, recorded, tmp_path, capsys):
    out, depth = tmp_path / "sharp.png", tmp_path / "depth.exr"
    assert main(["composite", str(recorded), "-o", str(out), "--depth-out", str(depth)]) == 0
    img, meta = io.read_image(out)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    settings = meta["settings"]
    assert settings["mode"] == "allfocus" and settings["halo"] is True
    assert (
        settings["focal_length_mm"] == 28.0 and settings["reference_index"] == sim.reference_index
    )
    assert settings["pipeline_version"] and len(settings["lens_positions_dpt"]) == Z
    assert "alignment_model" in settings
    d, dmeta = io.read_image(depth)
    assert d.dtype == np.float32 and dmeta["units"] == "dpt" and dmeta["kind"] == "depth"
    near = sim.depth_dpt > 1.5  # the occluder (2.2 dpt) against the background (0.5 dpt)
    assert np.median(d[..., 0][near]) - np.median(d[..., 0][~near]) > 1.0
    # the composite is close to the pinhole truth
    truth = io.to_srgb8(sim.allinfocus).astype(np.float64)

    def psnr(a):
        return 10 * np.log10(255**2 / np.mean((a.astype(np.float64) - truth) ** 2))

    # above the best single slice and the naive argmax floor, each by a margin
    from focusd.pipeline.naive import naive_argmax
    from focusd.pipeline.process import PreparedStack

    best_slice = max(psnr(f) for f in PreparedStack(sim.to_focal_stack()).frames)
    floor = psnr(np.rint(np.clip(naive_argmax(sim.frames, sim.lens_positions_dpt(),
                                              focal_length_mm=28.0), 0, 1) * 255))
    # measured: 39.1 dB, the best slice 34.4, the floor 38.6 (7 slices at f/1.4: few pixels
    # lie between two slices' depth of field, so the floor's per-pixel pick is nearly right)
    assert psnr(img) > best_slice + 3.0 and psnr(img) > floor + 0.3, (psnr(img), best_slice, floor)
    assert "sharp.png" in capsys.readouterr().out


def test_nothing_is_overwritten_without_the_flag(recorded, tmp_path, capsys):
    out = tmp_path / "x.tif"
    out.write_bytes(b"keep me")
    assert main(["composite", str(recorded), "-o", str(out)]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"keep me"
    assert (
        main(["composite", str(recorded), "-o", str(out), "--overwrite", "--preset", "preview"])
        == 0
    )
    img, meta = io.read_image(out)
    assert img.dtype == np.uint16 and meta["settings"]["halo"] is False


def test_reduced_exr_and_debug_dir(recorded, tmp_path):
    out, dbg = tmp_path / "shallow.exr", tmp_path / "dbg"
    argv = [
        "composite",
        str(recorded),
        "-o",
        str(out),
        "--mode",
        "reduced",
        "--focus-m",
        "0.8",
        "--f-number",
        "0.7",
        "--debug-dir",
        str(dbg),
    ]
    assert main(argv) == 0
    img, meta = io.read_image(out)
    assert img.dtype == np.float32 and meta["encoding"] == "linear"
    assert meta["settings"]["focus_dpt"] == pytest.approx(1.25)
    assert meta["settings"]["f_number_virtual"] == 0.7
    for name in cmd_composite.DEBUG_FILES:
        dimg, _ = io.read_image(dbg / name)
        assert dimg.dtype == np.uint8, name
    defocus, _ = io.read_image(dbg / "defocus_requested.png")
    assert defocus.max() == 255 and defocus[..., 2].min() < 50  # orange where blurry


def test_plain_folder_needs_optics_for_reduced_and_names_the_flag(plain, tmp_path, capsys):
    out = tmp_path / "r.png"
    argv = [
        "composite",
        str(plain),
        "-o",
        str(out),
        "--mode",
        "reduced",
        "--focus-dpt",
        "1",
        "--f-number",
        "1",
    ]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "--focal-length-mm" in err and "Traceback" not in err
    assert not out.exists()
    # all-in-focus works without optics, in slice-index units
    assert main(["composite", str(plain), "-o", str(out)]) == 0
    _, meta = io.read_image(out)
    assert meta["settings"]["units"] == "slice_index"
    assert meta["settings"]["blur_per_step_px"] > 0
    assert any("guessed from focus breathing" in n for n in meta["settings"]["notes"])
    # the sweep's direction, when the user knows it, goes into the metadata's notes
    swept = tmp_path / "swept.png"
    assert main(["composite", str(plain), "-o", str(swept), "--sweep", "far-to-near"]) == 0
    _, meta = io.read_image(swept)
    assert any(f"slice {Z - 1} taken as the nearest (sweep='far-to-near')" in n
               for n in meta["settings"]["notes"])
    # and with the optics flags it is physical
    positions = ",".join(f"{p:g}" for p in np.linspace(0, 2.5, Z))
    argv = [
        "composite",
        str(plain),
        "-o",
        str(out),
        "--overwrite",
        "--mode",
        "reduced",
        "--focus-dpt",
        "1",
        "--k",
        "1",
        "--focal-length-mm",
        "28",
        "--f-number-stack",
        "1.4",
        "--pixel-pitch-mm",
        str(22.3 / W),
        "--lens-positions-dpt",
        positions,
    ]
    assert main(argv) == 0
    _, meta = io.read_image(out)
    assert meta["settings"]["units"] == "dpt" and meta["settings"]["k"] == 1.0


def test_plain_folder_refocuses_at_a_pixel_or_a_slice(sim, plain, tmp_path, capsys):
    near = sim.depth_dpt > 1.5  # the occluder (2.2 dpt) against the background (0.5 dpt)
    ys, xs = np.nonzero(cv2.erode(near.astype(np.uint8), np.ones((11, 11), np.uint8)))
    x, y = int(xs[len(xs) // 2]), int(ys[len(ys) // 2])
    sharp, at, by_slice = (tmp_path / f"{n}.png" for n in ("sharp", "at", "slice"))
    reduced = ["--mode", "reduced", "--k", "1"]
    assert main(["composite", str(plain), "-o", str(sharp)]) == 0
    assert main(["composite", str(plain), "-o", str(at), *reduced, "--focus-at", f"{x},{y}"]) == 0
    assert f"--focus-at {x},{y}: sharpest in slice" in capsys.readouterr().out
    image, meta = io.read_image(at)
    settings = meta["settings"]
    assert settings["units"] == "slice_index" and settings["focus_dpt"] is None
    true_index = (Z - 1) * float(np.median(sim.depth_dpt[near])) / 2.5
    assert settings["focus_index"] == pytest.approx(true_index, abs=1.25)
    # the occluder stays as sharp as in the all-in-focus composite, the background blurs
    # (measured: mean change 0.9 vs 7.9 levels; the focus read at the pixel is slice 6.0, truth 5.3)
    base, _ = io.read_image(sharp)
    change = np.abs(image.astype(np.float64) - base).mean(axis=2)
    inner = cv2.erode(near.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    outer = cv2.erode((~near).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert change[outer].mean() > 3 * change[inner].mean(), (change[outer].mean(),
                                                              change[inner].mean())
    # the same focus as a slice number gives the same image
    focus = repr(settings["focus_index"])
    assert main(["composite", str(plain), "-o", str(by_slice), *reduced, "--focus-slice", focus]) == 0
    np.testing.assert_array_equal(io.read_image(by_slice)[0], image)
    # a pixel outside the image, a slice outside the stack: errors naming the range
    for flag, value, message in (("--focus-at", f"{W},0", "outside"),
                                 ("--focus-slice", str(Z), f"0..{Z - 1}")):
        argv = ["composite", str(plain), "-o", str(tmp_path / "x.png"), *reduced, flag, value]
        assert main(argv) == 1
        assert message in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["-o", "out.bmp"], "unknown image format"),
        (["-o", "out.png", "--depth-out", "d.png"], ".exr or .tif"),
        (["-o", "out.png", "--mode", "reduced", "--f-number", "1"], "needs a focus"),
        (["-o", "out.png", "--mode", "reduced", "--k", "1", "--focus-at", "3;4"], "X,Y"),
        (["-o", "out.png", "--focus-slice", "1"], "reduced only"),
        (["-o", "out.png", "--mode", "reduced", "--focus-dpt", "1"], "--f-number N"),
        (["-o", "out.png", "--focus-dpt", "1"], "reduced only"),
        (["-o", "out.png", "--align", "calibration"], "exactly one FILE"),
        (["-o", "out.png", "--align", "sideways"], "choose one of"),
        (["-o", "out.png", "--halo-min-confidence", "2"], "0..1"),
    ],
)
def test_usage_errors_exit_2(recorded, tmp_path, capsys, monkeypatch, extra, message):
    monkeypatch.chdir(tmp_path)
    assert main(["composite", str(recorded), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out.png").exists()


def test_align_with_a_scale_calibration_file(sim, recorded, tmp_path):
    import focusd.pipeline.align as align
    cal = align.fit_scale_calibration(sim.frames, sim.lens_positions_dpt(), focal_length_mm=28.0)
    path = align.save_calibration(cal, tmp_path / "cal.json")
    out = tmp_path / "cal.png"
    assert (
        main(["composite", str(recorded), "-o", str(out), "--align", "calibration", str(path)]) == 0
    )
    _, meta = io.read_image(out)
    assert meta["settings"]["align"] == "calibration"


def test_progress_only_on_a_terminal_and_not_when_quiet():
    """Issue 17 item 2: stage, k of n, elapsed and an estimate on a terminal; nothing in a pipe
    or with --quiet."""
    import io as stdio

    from focusd.daemon.commands.progress import Progress

    class Tty(stdio.StringIO):
        def isatty(self):
            return True

    tty, pipe, quiet = Tty(), stdio.StringIO(), Tty()
    for stream, kw in ((tty, {}), (pipe, {}), (quiet, {"quiet": True})):
        p = Progress("focusd composite", stream=stream, min_interval_s=0.0, **kw)
        for done in range(1, 33):
            p("load", done, 32)
        p.fraction("depth", 0.5)
        p.close()
    drawn = tty.getvalue()
    assert "focusd composite: load" in drawn and "32/32" in drawn and "<" in drawn  # elapsed<eta
    assert "focusd composite: depth" in drawn and "50/100" in drawn
    assert pipe.getvalue() == "" and quiet.getvalue() == ""


def test_composite_reports_loading_frame_by_frame(recorded, tmp_path, monkeypatch):
    from focusd.daemon.commands import progress as progress_mod

    calls = []
    monkeypatch.setattr(progress_mod.Progress, "__call__",
                        lambda self, stage, done, total: calls.append((stage, done, total)))
    assert main(["composite", str(recorded), "-o", str(tmp_path / "aif.png"), "--quiet"]) == 0
    loads = [c for c in calls if c[0] == "load"]
    n = loads[-1][2]
    assert [d for _, d, _ in loads] == list(range(1, n + 1)) and n >= 2


def test_an_output_may_not_replace_an_input(recorded, tmp_path, capsys):
    """Issue 15 item 4: --overwrite never replaces a slice of the stack read."""
    import shutil

    stack = tmp_path / "stack"
    shutil.copytree(recorded, stack)
    frame = sorted(stack.glob("frame_*"))[1]
    before = {p.name: p.read_bytes() for p in stack.iterdir()}
    assert main(["composite", str(stack), "-o", str(frame), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert "one of the stack's own input files" in err and err.count("\n") == 1, err
    assert {p.name: p.read_bytes() for p in stack.iterdir()} == before
    # a new file beside the slices is fine
    assert main(["composite", str(stack), "-o", str(stack / "aif.png")]) == 0
    capsys.readouterr()
    assert {p.name: p.read_bytes() for p in stack.iterdir() if p.name in before} == before
