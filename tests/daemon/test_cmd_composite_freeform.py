import json

import cv2
import numpy as np
import pytest

from focusd.daemon.cli import main
from focusd.daemon.commands import composite as cmd_composite
from focusd.pipeline import io
from focusd.pipeline.stack import write_stack

W, H, Z = 144, 96, 6
CAT_DPT = 1.0  # the "layers" scene's middle card (the cat) at 1 m


@pytest.fixture(scope="module")
def sim():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene
    opt = scene.SimOptics(28.0, 1.4, 22.3 / W, W, H, 0.0, 2.5)
    return render.simulate_stack(scene.make_scene("layers"), opt, np.linspace(0, 2.5, Z), seed=3)


@pytest.fixture(scope="module")
def recorded(sim, tmp_path_factory):
    return write_stack(sim.to_focal_stack(), tmp_path_factory.mktemp("rec") / "stack")


def _inner(mask, r=4):
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * r + 1,) * 2, np.uint8)).astype(bool)


def _cat(sim):
    return np.abs(sim.depth_dpt - CAT_DPT) < 0.05


def _scribble(mask, kind):
    ys, xs = np.nonzero(_inner(mask, 6))
    cy, cx = np.median(ys), np.median(xs)
    near = np.argsort((ys - cy) ** 2 + (xs - cx) ** 2)[:30:6]
    return {
        "kind": kind,
        "points": [[int(xs[j]), int(ys[j])] for j in near],
        "radius_px": 3,
        "strength": 1.0,
    }


def test_markup_strokes_blur_the_stroked_object_and_debug_files(sim, recorded, tmp_path, capsys):
    strokes = tmp_path / "strokes.json"
    strokes.write_text(json.dumps([_scribble(_cat(sim), "defocus")]))
    out, dbg = tmp_path / "freeform.png", tmp_path / "dbg"
    argv = ["composite", str(recorded), "-o", str(out), "--mode", "freeform"]
    assert main([*argv, "--markup", str(strokes), "--debug-dir", str(dbg)]) == 0
    img, meta = io.read_image(out)
    assert img.shape == (H, W, 3)
    assert meta["settings"]["mode"] == "freeform" and meta["settings"]["halo"] is True
    assert meta["freeform"]["markup"] == str(strokes)
    assert meta["freeform"]["pilot_range_dpt"] is None  # no pilot stroke: all-in-focus pilot
    for name in cmd_composite.DEBUG_FILES + cmd_composite.FREEFORM_DEBUG_FILES:
        assert (dbg / name).is_file(), name
    markup, _ = io.read_image(dbg / "markup.png")
    cat = _inner(_cat(sim))
    # orange (blur) inside the cat, white on the rest
    r, g, b = (np.median(markup[..., i][cat]) for i in range(3))
    assert r == 255 and b < 60 and g < 170
    assert np.median(markup[..., 2][_inner(~_cat(sim))]) == 255
    c_star, cmeta = io.read_image(dbg / "defocus_freeform.exr")
    assert cmeta["units"] == "pixels"
    assert np.median(np.abs(c_star[..., 0][cat])) > 1.5
    assert np.median(np.abs(c_star[..., 0][_inner(~_cat(sim))])) < 0.05
    # the composite is blurrier than the all-in-focus one inside the cat only
    sharp = tmp_path / "sharp.png"
    assert main(["composite", str(recorded), "-o", str(sharp)]) == 0
    ref, _ = io.read_image(sharp)

    def detail(image, mask):
        g = cv2.cvtColor(image.astype(np.float32), cv2.COLOR_RGB2GRAY)
        return float(np.mean(np.abs(cv2.Laplacian(cv2.GaussianBlur(g, (0, 0), 0.8), -1))[mask]))

    assert detail(img, cat) < 0.75 * detail(ref, cat)
    capsys.readouterr()


def test_defocus_map_file_is_used_as_given(sim, recorded, tmp_path):
    # a known request: sharp on the left, 3 px of blur on the right (behind = positive)
    c_px = np.zeros((H, W, 1), np.float32)
    c_px[:, W // 2 :] = 3.0
    cmap = tmp_path / "c.exr"
    io.write_image(cmap, c_px)
    out, dbg = tmp_path / "ff.exr", tmp_path / "dbg"
    argv = ["composite", str(recorded), "-o", str(out), "--mode", "freeform"]
    assert main([*argv, "--defocus-map", str(cmap), "--debug-dir", str(dbg), "--halo", "off"]) == 0
    _, meta = io.read_image(out)
    assert meta["freeform"] == {"defocus_map": str(cmap)}
    requested, _ = io.read_image(dbg / "defocus_freeform.exr")
    np.testing.assert_allclose(requested[..., 0], c_px[..., 0], atol=1e-5)


@pytest.fixture(scope="module")
def plain(sim, as_plain_folder):
    return as_plain_folder(sim.frames)


def test_a_plain_folder_takes_markup_and_defocus_maps_without_optics(sim, plain, tmp_path):
    strokes = tmp_path / "strokes.json"
    strokes.write_text(json.dumps([_scribble(_cat(sim), "defocus")]))
    out, sharp = tmp_path / "freeform.png", tmp_path / "sharp.png"
    argv = ["composite", str(plain), "-o", str(out), "--mode", "freeform"]
    assert main([*argv, "--markup", str(strokes)]) == 0
    assert main(["composite", str(plain), "-o", str(sharp)]) == 0
    img, meta = io.read_image(out)
    assert meta["settings"]["units"] == "slice_index" and meta["settings"]["mode"] == "freeform"
    ref, _ = io.read_image(sharp)
    cat, rest = _inner(_cat(sim)), _inner(~_cat(sim))

    def detail(image, mask):
        g = cv2.cvtColor(image.astype(np.float32), cv2.COLOR_RGB2GRAY)
        return float(np.mean(np.abs(cv2.Laplacian(cv2.GaussianBlur(g, (0, 0), 0.8), -1))[mask]))

    # the cat blurs, the rest keeps its detail (measured with optics: the same strokes)
    assert detail(img, cat) < 0.75 * detail(ref, cat)
    assert detail(img, rest) == pytest.approx(detail(ref, rest), rel=0.1)
    # a defocus map in pixels is requested as given, through the measured blur per slice
    c_px = np.zeros((H, W, 1), np.float32)
    c_px[:, W // 2 :] = 2.0
    cmap, dbg = tmp_path / "c.exr", tmp_path / "dbg"
    io.write_image(cmap, c_px)
    assert main([*argv, "--overwrite", "--defocus-map", str(cmap), "--debug-dir", str(dbg)]) == 0
    requested, _ = io.read_image(dbg / "defocus_freeform.exr")
    np.testing.assert_allclose(requested[..., 0], c_px[..., 0], atol=1e-5)


def test_freeform_usage_errors(sim, recorded, tmp_path, capsys):
    out = tmp_path / "x.png"
    base = ["composite", str(recorded), "-o", str(out)]
    strokes = tmp_path / "s.json"
    strokes.write_text(json.dumps([_scribble(_cat(sim), "focus")]))
    assert main([*base, "--markup", str(strokes)]) == 2  # needs --mode freeform
    assert "--mode freeform" in capsys.readouterr().err
    assert main([*base, "--mode", "freeform"]) == 2
    assert "--defocus-map FILE or --markup" in capsys.readouterr().err
    assert main([*base, "--mode", "freeform", "--markup", str(tmp_path / "none.json")]) == 2
    assert "no such file" in capsys.readouterr().err
    outside = tmp_path / "outside.json"
    outside.write_text(json.dumps([{"kind": "focus", "points": [[W + 5, 1]], "radius_px": 2}]))
    assert main([*base, "--mode", "freeform", "--markup", str(outside)]) == 1
    err = capsys.readouterr().err
    assert "outside the 144x96 image" in err and "Traceback" not in err
    small = tmp_path / "small.exr"
    io.write_image(small, np.zeros((10, 10, 1), np.float32))
    assert main([*base, "--mode", "freeform", "--defocus-map", str(small)]) == 1
    assert "the output is 144x96" in capsys.readouterr().err
    assert not out.exists()


def test_beyond_synthetic_reports_and_blurs(sim, recorded, tmp_path):
    # focused near the near end at f/0.5: the background needs far more blur than any slice has
    base = ["composite", str(recorded), "--mode", "reduced", "--focus-dpt", "2.3"]
    clamp, synth = tmp_path / "clamp.png", tmp_path / "synth.png"
    assert main([*base, "--f-number", "0.5", "-o", str(clamp)]) == 0
    assert main([*base, "--f-number", "0.5", "-o", str(synth), "--beyond", "synthetic"]) == 0
    c_img, c_meta = io.read_image(clamp)
    s_img, s_meta = io.read_image(synth)
    assert c_meta["beyond"]["mode"] == "clamp" and s_meta["beyond"]["mode"] == "synthetic"
    far = sim.depth_dpt < 0.5  # the background at 3.5 m
    beyond = c_meta["beyond"]["pixels_beyond_stack"]
    assert beyond == s_meta["beyond"]["pixels_blurred"] and beyond > 0.8 * far.sum()
    assert s_meta["beyond"]["synthetic_blur"] is True
    g = [cv2.cvtColor(i.astype(np.float32), cv2.COLOR_RGB2GRAY) for i in (c_img, s_img)]
    detail = [float(np.abs(cv2.Laplacian(x, -1))[_inner(far)].mean()) for x in g]
    assert detail[1] < 0.7 * detail[0], detail


def test_focus_aperture_block_uses_the_two_pass_algorithm(tmp_path):
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene
    opt = scene.SimOptics(28.0, 1.4, 22.3 / 96, 96, 64, 0.0, 2.5)
    lens, fnum = render.focus_aperture_grid(np.linspace(0, 2.5, 5), (1.4, 4.0))
    ss = render.simulate_stack(scene.make_scene("occluder"), opt, lens, f_numbers=fnum, seed=1)
    rec = write_stack(ss.to_focal_stack(), tmp_path / "block")
    out = tmp_path / "sharp.png"
    assert main(["composite", str(rec), "-o", str(out), "--debug-dir", str(tmp_path / "d")]) == 0
    _, meta = io.read_image(out)
    s = meta["settings"]
    assert s["focus_aperture_block"] is True and s["block_f_numbers"] == [1.4, 4.0]
    assert s["block_narrowed_pixels"] > 0 and s["block_exposure_gains"][1] == pytest.approx(
        8.163265
    )
    # other modes use the widest aperture's focal stack, and say so
    out2 = tmp_path / "shallow.png"
    argv = ["composite", str(rec), "-o", str(out2), "--mode", "reduced", "--focus-dpt", "2"]
    assert main([*argv, "--k", "1"]) == 0
    _, meta2 = io.read_image(out2)
    assert "widest aperture only" in " ".join(meta2["settings"]["notes"])
    assert meta2["settings"]["f_number"] == 1.4
