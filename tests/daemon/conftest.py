import pytest

from focusd.pipeline import io


@pytest.fixture(scope="module")
def as_plain_folder(tmp_path_factory):
    """``write(frames) -> folder``: a stack's frames as numbered PNG files, the way other
    programs save a focal stack (no optics, no lens positions)."""

    def write(frames):
        folder = tmp_path_factory.mktemp("plain")
        for i, frame in enumerate(frames):
            io.write_image(folder / f"slice_{i:02d}.png", frame)
        return folder

    return write
