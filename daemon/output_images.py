"""Every image focusd writes: pixel encodings, depth pictures and one metadata schema.

The daemon's jobs, ``focusd composite``, ``focusd capture --composite`` and ``focusd demo`` all
write through these functions, so a file's metadata means the same whoever wrote it.

Metadata schema (JSON in the file's ImageDescription, scalar keys also as ``focusd:<key>``;
read back with :func:`focusd.pipeline.io.read_image`):

=====================  ==================================================================
``software``           ``"focusd <version>"`` (every file)
``kind``               ``allfocus`` | ``reduced`` | ``freeform`` | ``depth`` |
                       ``depth-colour`` | ``debug:<name>`` | ``truth-depth`` |
                       ``truth-allinfocus`` | ``figure``
``encoding``           composites: ``srgb`` (8/16-bit files) or ``linear`` (EXR)
``units``              depth maps: ``dpt`` (dioptres) or ``slice_index`` (no lens
                       positions: fractional slice index in sorted focus order)
``near``, ``far``      depth pictures: the depths at the ends of the colour scale
``source``             the stack read (path), when there is one
``camera``             the stack's optics (model, focal length, f-number, pixel pitch)
``lens_positions_dpt`` the slices' lens positions, dioptres (null when unknown)
``slices``, ``partial``  the stack's slice count; whether the sweep was cut short
``settings``           the pipeline's settings for this composite
``job``                the daemon job's id (daemon outputs)
=====================  ==================================================================

File names: a depth map is ``depth.exr`` (float32) and its picture ``depth.png``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

#: Output formats by file extension.
FORMATS = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png", ".tif": "tiff", ".tiff": "tiff",
           ".exr": "exr"}


def software() -> str:
    """The ``software`` metadata value: ``"focusd <version>"``."""
    from focusd.daemon import __version__

    return f"focusd {__version__}"


def stack_metadata(stack, **fields: Any) -> dict[str, Any]:
    """The schema's common keys for outputs of ``stack`` (a FocalStack), plus ``fields``."""
    from focusd.pipeline.io import to_jsonable

    positions = stack.lens_positions_dpt()
    meta: dict[str, Any] = {
        "software": software(),
        "source": None if stack.source is None else str(stack.source),
        "camera": stack.camera.to_json(),
        "lens_positions_dpt": None if positions is None else [float(p) for p in positions],
        "slices": len(stack),
        "partial": bool(stack.partial),
    }
    meta.update(fields)
    return to_jsonable(meta)


def format_of(path: str | os.PathLike) -> str:
    """``jpeg`` | ``png`` | ``tiff`` | ``exr`` from the file name (ValueError otherwise)."""
    ext = Path(path).suffix.lower()
    if ext not in FORMATS:
        raise ValueError(f"{path}: unknown image format {ext!r}; use .png, .jpg, .tif or .exr")
    return FORMATS[ext]


# ------------------------------------------------------------------------------ pixels
def value_scale(dtype: np.dtype) -> float:
    """Full-scale value of frames of ``dtype`` (a composite comes in its frames' scale)."""
    dtype = np.dtype(dtype)
    if dtype == np.uint8:
        return 255.0
    if dtype == np.uint16:
        return 65535.0
    return 1.0


def encode_for(fmt: str, image: np.ndarray, color: str, scale: float) -> np.ndarray:
    """A composite (any dtype, full scale ``scale``, encoding ``color`` "srgb" | "linear") as
    ``fmt`` stores it: 8-bit sRGB (jpeg), 16-bit sRGB (tiff), float32 linear (exr), and png in
    the source's precision: 8-bit for 8-bit frames (``scale`` 255), 16-bit for 16-bit and
    float frames (a 16-bit stack's composite does not lose its low bits to a PNG).

    Converted a block of rows at a time into the output array, so a 12 MP composite needs no
    image-sized float temporaries (they were the peak of a whole ``focusd composite``)."""
    dtype = _encoded_dtype(fmt, image, scale)
    if dtype is None:
        return image
    out = np.empty(image.shape, dtype)
    rows = _block_rows(image.shape)
    for y in range(0, image.shape[0], rows):
        out[y:y + rows] = _encode_block(fmt, image[y:y + rows], color, scale, dtype)
    return out


def _encoded_dtype(fmt: str, image: np.ndarray, scale: float) -> np.dtype | None:
    """The dtype ``fmt`` stores ``image`` in (see :func:`encode_for`), or None when the image
    is stored as it is."""
    if fmt in ("jpeg", "png") and image.dtype == np.uint8:
        return None
    if fmt == "tiff" and image.dtype == np.uint16:
        return None
    if fmt == "png" and image.dtype == np.uint16:
        return None
    deep = fmt == "tiff" or (fmt == "png" and float(scale) != 255.0)
    return np.dtype(np.float32 if fmt == "exr" else np.uint16 if deep else np.uint8)


def _encode_block(fmt: str, block: np.ndarray, color: str, scale: float,
                  dtype: np.dtype) -> np.ndarray:
    from focusd.pipeline.io import linear_to_srgb, srgb_to_linear

    values = np.clip(block.astype(np.float32) / np.float32(scale), 0.0, None)
    if fmt == "exr":
        return srgb_to_linear(np.clip(values, 0, 1)) if color == "srgb" else values
    srgb = np.clip(linear_to_srgb(values) if color == "linear" else values, 0.0, 1.0)
    if dtype == np.uint16:
        return (srgb * 65535.0 + 0.5).astype(np.uint16)
    return (srgb * 255.0 + 0.5).astype(np.uint8)


def preview_srgb8(image: np.ndarray, color: str, scale: float) -> np.ndarray:
    """A composite as 8-bit sRGB for display (the web editor's previews). sRGB-encoded values
    only need rescaling (one saturating OpenCV pass, ~10x faster than :func:`encode_for`)."""
    import cv2

    if color == "srgb":
        # composites are convex blends of non-negative frames, so the absolute value is a no-op
        return cv2.convertScaleAbs(image, alpha=255.0 / float(scale))
    return encode_for("jpeg", image, color, scale)


def depth_picture(depth: np.ndarray, near: float, far: float, *,
                  style: str = "turbo") -> np.ndarray:
    """A depth map as an 8-bit RGB picture, ``(H, W, 3)`` uint8.

    ``near``/``far`` are the depths (in the map's units) at the ends of the scale; NaN shows as
    far. ``style``: ``"turbo"`` (colour, red = near: the files focusd writes) or ``"grey"``
    (the paper's Figure 2: black = near, white = far; the web editor's overlay).
    """
    import cv2

    span = float(near) - float(far)
    if abs(span) < 1e-9:
        span = 1e-9
    norm = np.clip((np.nan_to_num(depth, nan=far) - float(far)) / span, 0.0, 1.0)
    if style == "grey":
        grey = ((1.0 - norm) * 255.0 + 0.5).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=2)
    if style != "turbo":
        raise ValueError(f"style must be 'turbo' or 'grey', got {style!r}")
    bgr = cv2.applyColorMap((norm * 255.0 + 0.5).astype(np.uint8), cv2.COLORMAP_TURBO)
    return np.ascontiguousarray(bgr[..., ::-1])


def depth_span(depth: np.ndarray) -> tuple[float, float]:
    """(near, far) spanning the depths present (99th and 1st percentile), so a scene in a small
    part of the lens range still shows its layers."""
    far, near = (float(v) for v in np.nanpercentile(depth, [1.0, 99.0]))
    if not (np.isfinite(far) and np.isfinite(near)):
        return 1.0, 0.0
    if near - far < 1e-6:
        far, near = far - 0.5, near + 0.5
    return near, far


# ------------------------------------------------------------------------------ files
def write_composite(path: str | os.PathLike, image: np.ndarray, *, color: str, scale: float,
                    metadata: Mapping[str, Any], overwrite: bool = False,
                    quality: int = 95) -> Path:
    """Write a composite (the pipeline's image, frames' scale ``scale``, encoding ``color``)
    atomically in the format its extension names, with ``metadata`` plus ``software`` and
    ``encoding``."""
    from focusd.pipeline.io import write_image

    fmt = format_of(path)
    meta = {**metadata, "software": software(),
            "encoding": "linear" if fmt == "exr" else "srgb"}
    return write_image(path, encoded_bands(fmt, image, color, scale), metadata=meta,
                       overwrite=overwrite, quality=quality)


def encoded_bands(fmt: str, image: np.ndarray, color: str, scale: float):
    """:func:`encode_for` a block of rows at a time as the writer asks for them
    (:class:`focusd.pipeline.io.RowBands`; the same values): no image-sized buffer in the
    file's dtype, and each block converted while the encoder compresses the one before. An
    image already in the file's dtype is given as it is."""
    from focusd.pipeline.io import RowBands

    dtype = _encoded_dtype(fmt, image, scale)
    if dtype is None:
        return image
    shape = image.shape if image.ndim == 3 else (*image.shape, 1)

    def band(y0: int, y1: int) -> np.ndarray:
        return _encode_block(fmt, image[y0:y1], color, scale, dtype).reshape(y1 - y0, *shape[1:])

    return RowBands(shape=tuple(shape), dtype=dtype, rows=_block_rows(image.shape), band=band)


def _block_rows(shape) -> int:
    """Rows of ~1 M values: the blocks :func:`encode_for` converts at a time."""
    return max(1, (1 << 20) // max(1, int(np.prod(shape[1:]))))


def write_depth(path: str | os.PathLike, depth: np.ndarray, *, units: str,
                metadata: Mapping[str, Any], overwrite: bool = False) -> Path:
    """Write a depth map ``(H, W)`` as float32 (``.exr`` or ``.tif``; NaN written as 0) with
    ``kind`` "depth" and ``units`` "dpt" | "slice_index"."""
    from focusd.pipeline.io import write_image

    if units not in ("dpt", "slice_index"):
        raise ValueError(f"units must be 'dpt' or 'slice_index', got {units!r}")
    from focusd.pipeline.io import RowBands

    depth = np.asarray(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2:
        values = np.ascontiguousarray(np.nan_to_num(depth, nan=0.0), dtype=np.float32)
    else:
        # converted a block of rows at a time as the encoder asks for them (no map-sized copy)
        values = RowBands(
            shape=(*depth.shape, 1), dtype=np.dtype(np.float32), rows=_block_rows(depth.shape),
            band=lambda y0, y1: np.nan_to_num(depth[y0:y1], nan=0.0).astype(np.float32)[..., None])
    meta = {**metadata, "software": software(), "kind": "depth", "units": units}
    return write_image(path, values, metadata=meta, overwrite=overwrite)


def write_depth_picture(path: str | os.PathLike, depth: np.ndarray, *, units: str,
                        metadata: Mapping[str, Any], near: float | None = None,
                        far: float | None = None, overwrite: bool = False) -> Path:
    """Write :func:`depth_picture` (turbo, red = near) of ``depth``; ``near``/``far`` default to
    the depths present (:func:`depth_span`) and are recorded in the metadata."""
    from focusd.pipeline.io import write_image

    if near is None or far is None:
        near, far = depth_span(depth)
    meta = {**metadata, "software": software(), "kind": "depth-colour", "units": units,
            "near": float(near), "far": float(far), "colormap": "turbo, red = near"}
    return write_image(path, depth_picture(depth, near, far), metadata=meta, overwrite=overwrite)


def write_picture(path: str | os.PathLike, pixels: np.ndarray, *, kind: str,
                  metadata: Mapping[str, Any] | None = None, overwrite: bool = False) -> Path:
    """Write any other image focusd makes (debug maps, the simulator's truth, contact sheets,
    figures) as given, with the schema's ``software`` and ``kind``."""
    from focusd.pipeline.io import write_image

    meta = {**(metadata or {}), "software": software(), "kind": kind}
    return write_image(path, pixels, metadata=meta, overwrite=overwrite)

