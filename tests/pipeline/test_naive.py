"""The naive argmax floor: a known answer, the shared tool's output bit for bit, bad input."""

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from focusd.pipeline.errors import StackError
from focusd.pipeline.naive import naive_argmax, to_uint16
from focusd.pipeline.stack import read_stack

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared"
TOOL = SHARED / "tools" / "naive_argmax.py"
INDEPENDENT = SHARED / "data" / "independent"


def test_each_pixel_takes_the_slice_that_is_sharp_there():
    rng = np.random.default_rng(3)
    texture = rng.uniform(0, 1, (64, 64, 3)).astype(np.float32)
    blurred = cv2.GaussianBlur(texture, (0, 0), 3)
    left_sharp = blurred.copy()
    left_sharp[:, :32] = texture[:, :32]
    right_sharp = blurred.copy()
    right_sharp[:, 32:] = texture[:, 32:]
    out = naive_argmax(np.stack([left_sharp, right_sharp]), [1.0, 1.0], focal_length_mm=28.0)
    # away from the seam (the 5x5 box and the Laplacian reach 3 px) every pixel is the sharp one
    np.testing.assert_array_equal(out[:, :29], texture[:, :29])
    np.testing.assert_array_equal(out[:, 35:], texture[:, 35:])


def test_identical_slices_give_that_slice():
    frame = np.random.default_rng(0).integers(0, 65535, (40, 50, 3), dtype=np.uint16)
    out = naive_argmax(np.stack([frame] * 3), [2.0, 2.0, 2.0], focal_length_mm=5.0)
    np.testing.assert_array_equal(to_uint16(out), frame)


def test_slices_are_aligned_by_the_chief_ray_magnification():
    """A sharp slice focused nearer (larger on the sensor) is shrunk into the middle slice's
    geometry: a dot at distance d from the centre lands at d / s."""
    h = w = 101
    positions = [0.0, 4.0, 4.0]  # the middle slice (index 1) is the reference
    f = 50.0
    s = (1 / (1 / f - 0.0)) / (1 / (1 / f - 4.0 / 1000))  # slice 0 against the reference
    sharp = np.zeros((h, w), np.float32)
    sharp[50, 50 + 40] = 1.0  # 40 px right of the centre pixel (50, 50)
    flat = np.zeros((h, w), np.float32)
    out = naive_argmax(np.stack([sharp, flat, flat]), positions, focal_length_mm=f)
    x = np.argmax(out[50])
    assert abs(x - (50 + 40 / s)) <= 1.0


@pytest.mark.skipif(not TOOL.is_file() or not INDEPENDENT.is_dir(), reason="shared tools not present")
@pytest.mark.parametrize("scene", ["dslr-small", "highlights-small"])
def test_matches_the_shared_tool_bit_for_bit(scene, tmp_path):
    folder = INDEPENDENT / scene / "stack"
    stack = read_stack(folder)
    keep = [i for i, f in enumerate(stack.info) if abs(f.f_number - stack.camera.f_number) < 1e-6]
    ours = to_uint16(naive_argmax(stack.frames[keep], [stack.info[i].lens_position_dpt for i in keep],
                                  focal_length_mm=stack.camera.focal_length_mm))
    subprocess.run([sys.executable, str(TOOL), str(folder), str(tmp_path / "floor.png")], check=True)
    theirs = cv2.imread(str(tmp_path / "floor.png"), cv2.IMREAD_UNCHANGED)[..., ::-1]
    np.testing.assert_array_equal(ours, theirs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"frames": np.zeros((2, 8, 8, 4), np.uint8)}, "shape"),
        ({"frames": np.zeros((2, 8, 8), np.float64)}, "uint8, uint16 or float32"),
        ({"positions_dpt": [1.0]}, "positions_dpt has 1"),
        ({"positions_dpt": [1.0, np.nan]}, "finite"),
        ({"focal_length_mm": 0.0}, "focal_length_mm"),
        ({"window": 4}, "window"),
    ],
)
def test_bad_input_names_the_parameter(kwargs, match):
    args = {"frames": np.zeros((2, 8, 8, 3), np.uint8), "positions_dpt": [1.0, 2.0], "focal_length_mm": 28.0}
    args.update(kwargs)
    frames = args.pop("frames")
    positions = args.pop("positions_dpt")
    with pytest.raises(StackError, match=match):
        naive_argmax(frames, positions, **args)
