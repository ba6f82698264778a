"""Image files: the only module that imports OpenImageIO.

Reading returns pixels in the file's own dtype (``uint8``, ``uint16`` or ``float32``; half-float
and other float files are read as ``float32``) with shape ``(row, col, ch)``. Writing picks the
format from the extension and is atomic: the pixels go to a temporary sibling, are fsynced and
renamed over the target, so a crash or a full disk never leaves a half-written file under the
final name.

Metadata travels as a JSON object in the standard ``ImageDescription`` attribute, which PNG, TIFF,
JPEG and EXR all carry, and additionally as ``focusd:<key>`` attributes where the format keeps
arbitrary attributes (EXR, PNG text chunks).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from focusd.pipeline.errors import ImageIOError

#: Extensions that :func:`read_image` and :func:`write_image` accept.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr")

# dtype each output format stores; None means "keep uint8 or uint16 as given".
_WRITE_DTYPES: dict[str, tuple[str, ...]] = {
    ".png": ("uint8", "uint16"),
    ".jpg": ("uint8",),
    ".jpeg": ("uint8",),
    ".tif": ("uint8", "uint16", "float32"),
    ".tiff": ("uint8", "uint16", "float32"),
    ".exr": ("float32",),
}

#: zlib level of the PNG files :func:`write_image` writes (0-9), and libpng's PNG_FILTER_UP.
PNG_COMPRESSION_LEVEL = 2
PNG_FILTER_UP = 0x20

_EXIF_HINTS = {
    "FNumber": "f_number",
    "Exif:FocalLength": "focal_length_mm",
    "Make": "make",
    "Model": "model",
}


def _oiio():
    import OpenImageIO as oiio  # noqa: N813 - the library's own name

    return oiio


def image_extension(path: str | os.PathLike) -> str:
    ext = Path(path).suffix.lower()
    if ext not in IMAGE_EXTENSIONS:
        raise ImageIOError(
            f"{path}: unsupported image extension {ext!r}; use one of {', '.join(IMAGE_EXTENSIONS)}"
        )
    return ext


def _oneline(message: object) -> str:
    """A library's (possibly multi-line) message as one line."""
    return " ".join(str(message).split())


#: Deepest nesting of arrays and objects :func:`loads_json` accepts: far beyond any document
#: focusd reads or writes (3-4 levels), far below the recursion that would crash the parser.
JSON_MAX_DEPTH = 64


def loads_json(text: str | bytes, *, max_depth: int = JSON_MAX_DEPTH) -> Any:
    """``json.loads`` with the nesting bounded first: a few kilobytes of ``[[[[...`` would
    otherwise raise RecursionError from the parser. Raises ValueError (as json.loads does for
    bad JSON) naming the limit."""
    if isinstance(text, bytes | bytearray):
        text = bytes(text).decode("utf-8")
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > max_depth:
                    raise ValueError(f"nested deeper than {max_depth} levels")
        elif ch in "]}":
            depth -= 1
    return json.loads(text)


def _spec_metadata(spec) -> dict[str, Any]:
    meta: dict[str, Any] = {}
    desc = spec.getattribute("ImageDescription")
    if isinstance(desc, str) and desc.startswith("{"):
        try:
            parsed = loads_json(desc)
        except ValueError:
            parsed = None
        if isinstance(parsed, dict):
            meta.update(parsed)
    elif isinstance(desc, str) and desc:
        meta["description"] = desc
    for attr in spec.extra_attribs:
        name = attr.name
        if name.startswith("focusd:") and name[7:] not in meta:
            meta[name[7:]] = attr.value
    exif = {}
    for attr_name, key in _EXIF_HINTS.items():
        value = spec.getattribute(attr_name)
        if isinstance(value, str) and value.strip():
            exif[key] = value.strip()
        elif isinstance(value, (int, float)) and value > 0:
            exif[key] = float(f"{float(value):.4g}")
    if exif:
        meta["exif"] = exif
    return meta


def read_image_header(path: str | os.PathLike) -> tuple[int, int, int, np.dtype, dict[str, Any]]:
    """Size, channels, dtype and metadata of an image without reading its pixels.

    Returns ``(height, width, channels, dtype, metadata)``; dtype is what :func:`read_image`
    will return (uint8, uint16 or float32).
    """
    oiio = _oiio()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageIOError(f"{path}: cannot open image ({_oneline(oiio.geterror() or 'unknown error')})")
    try:
        spec = inp.spec()
        return spec.height, spec.width, spec.nchannels, _read_dtype(spec), _spec_metadata(spec)
    finally:
        inp.close()


def _read_dtype(spec) -> np.dtype:
    fmt = str(spec.format)
    if fmt == "uint8":
        return np.dtype(np.uint8)
    if fmt == "uint16":
        return np.dtype(np.uint16)
    if fmt in ("uint10", "uint12") or spec.getattribute("oiio:BitsPerSample") in (10, 12):
        return np.dtype(np.uint16)
    if fmt.startswith("uint") or fmt.startswith("int"):
        return np.dtype(np.uint16)
    return np.dtype(np.float32)


def read_image(
    path: str | os.PathLike, *, out: np.ndarray | None = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """Read an image file.

    Parameters
    ----------
    path : path-like
        ``.png``, ``.jpg``, ``.tif`` or ``.exr`` (anything OpenImageIO reads).
    out : ndarray, optional
        ``(row, col, ch)`` array of the right shape and dtype to read into (for example one slice
        of a preallocated stack), so no second copy is made.

    Returns
    -------
    pixels : ndarray ``(row, col, ch)``, uint8, uint16 or float32 (the file's own depth).
    metadata : dict
        The focusd metadata stored by :func:`write_image`, plus ``exif`` hints where present.
    """
    oiio = _oiio()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise ImageIOError(f"{path}: cannot read image ({_oneline(oiio.geterror() or 'unknown error')})")
    try:
        spec = inp.spec()
        dtype = _read_dtype(spec)
        typedesc = {np.uint8: oiio.UINT8, np.uint16: oiio.UINT16}.get(dtype.type, oiio.FLOAT)
        shape = (spec.height, spec.width, spec.nchannels)
        if out is not None and (out.shape != shape or out.dtype != dtype):
            raise ImageIOError(f"{path}: is {shape} {dtype}, expected {out.shape} {out.dtype}")
        if spec.tile_width == 0 and spec.depth <= 1:
            pixels = _read_scanlines(inp, spec, typedesc, dtype, out, path)
        else:
            pixels = _read_whole(inp, spec, typedesc, dtype, out, path)
        meta = _spec_metadata(spec)
    finally:
        inp.close()
    return pixels, meta


#: Bytes of pixels :func:`read_image` decodes per call into a scanline file: a few hundred
#: kilobytes stay in the cache on their way into the output, where a whole 12 MP frame read
#: at once is a second frame-sized buffer (allocated, faulted in, copied): a 16-bit TIFF
#: decodes in 0.17 s of CPU instead of 0.25 s, a JPEG in 0.036 s instead of 0.057 s.
READ_CHUNK_BYTES = 384 << 10


def _read_scanlines(inp, spec, typedesc, dtype: np.dtype, out: np.ndarray | None, path):
    """A scanline image read a band of rows at a time into ``out`` (or a new array)."""
    h, w, c = spec.height, spec.width, spec.nchannels
    pixels = np.empty((h, w, c), dtype) if out is None else out
    if not pixels.flags.writeable:
        raise ImageIOError(f"{path}: the output array is read-only")
    rows = max(1, READ_CHUNK_BYTES // max(1, w * c * dtype.itemsize))
    for y in range(0, h, rows):
        y1 = min(h, y + rows)
        band = inp.read_scanlines(0, 0, spec.y + y, spec.y + y1, spec.z, 0, c, typedesc)
        if band is None:
            raise ImageIOError(f"{path}: cannot decode pixels ({_oneline(inp.geterror() or 'corrupt file?')})")
        pixels[y:y1] = np.asarray(band, dtype=dtype).reshape(y1 - y, w, c)
    return pixels


def _read_whole(inp, spec, typedesc, dtype: np.dtype, out: np.ndarray | None, path):
    """A tiled (or volume) image read at once, copied into ``out`` when given."""
    pixels = inp.read_image(0, 0, 0, spec.nchannels, typedesc)
    if pixels is None:
        raise ImageIOError(f"{path}: cannot decode pixels ({_oneline(inp.geterror() or 'corrupt file?')})")
    pixels = np.asarray(pixels, dtype=dtype)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if out is None:
        return pixels
    if out.shape != pixels.shape:
        raise ImageIOError(f"{path}: is {pixels.shape} {pixels.dtype}, expected {out.shape} "
                           f"{out.dtype}")
    out[...] = pixels
    return out


def fsync_path(path: str | os.PathLike) -> None:
    """fsync a file or a folder (a folder's entry list: makes renames inside it durable).
    Best effort: file systems that cannot fsync a folder are ignored."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    # os.umask can only be read by setting it; restore it at once.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _publish(tmp: Path, target: Path) -> None:
    """Give a finished temporary file the permissions a plain open() would have, fsync it and
    rename it over ``target`` (mkstemp creates files readable by the owner only)."""
    os.chmod(tmp, 0o666 & ~_umask())
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, target)


def to_jsonable(value: Any) -> Any:
    """Make metadata JSON-friendly: numpy scalars and small arrays to Python values (large
    arrays to a short description), tuples to lists, dataclasses to dicts, paths and other
    objects to strings."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist() if value.size <= 64 else f"<array {value.shape} {value.dtype}>"
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value))
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


@dataclasses.dataclass(frozen=True)
class RowBands:
    """An image that :func:`write_image` takes a band of rows at a time, so that it is never
    whole in memory in the file's dtype and its bands are made while the encoder works:
    ``band(y0, y1)`` returns rows ``y0:y1`` as ``(y1 - y0, W, C)`` of ``dtype``, called for
    consecutive bands of ``rows`` rows (the last one shorter), one band ahead of the encoder
    on a worker thread (numpy and OpenImageIO's encoders release the GIL)."""

    shape: tuple[int, int, int]  # (H, W, C)
    dtype: np.dtype
    band: Callable[[int, int], np.ndarray]
    rows: int


def write_image(
    path: str | os.PathLike,
    pixels: np.ndarray | RowBands,
    *,
    metadata: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    quality: int = 95,
) -> Path:
    """Write an image atomically; the extension picks the format.

    Parameters
    ----------
    path : path-like
        Target file. ``.png`` stores uint8 or uint16, ``.tif`` uint8, uint16 or float32, ``.jpg``
        uint8, ``.exr`` float32 (linear). Convert before calling; a mismatch is an error, not a
        silent conversion.
    pixels : ndarray ``(row, col)`` or ``(row, col, ch)`` with 1, 3 or 4 channels, or
        :class:`RowBands` of that shape.
    metadata : mapping, optional
        JSON-serialisable key/values stored in the file (see module docstring).
    overwrite : bool
        Replace an existing file. Without it an existing target is an error.
    quality : int
        JPEG quality, 1..100.

    Returns
    -------
    The path written.
    """
    target = Path(path)
    ext = image_extension(target)
    pixels = _checked_pixels(target, ext, pixels)
    if target.exists() and not overwrite:
        raise ImageIOError(f"{target}: already exists (set overwrite to replace it)",
                           parameter="overwrite")
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise ImageIOError(f"{target}: folder {directory} does not exist")

    oiio = _oiio()
    spec = _output_spec(oiio, ext, pixels.shape, pixels.dtype, metadata, quality)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=f".tmp{ext}", dir=directory)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise ImageIOError(f"{target}: no writer for {ext} ({_oneline(oiio.geterror())})")
        if not out.open(str(tmp), spec):
            raise ImageIOError(f"{target}: cannot open for writing ({_oneline(out.geterror())})")
        try:
            written = _encode(out, pixels, target)
        except BaseException:
            out.close()
            raise
        error = out.geterror()
        closed = out.close()
        if not (written and closed):
            raise ImageIOError(f"{target}: write failed ({_oneline(error or out.geterror() or 'disk full?')})")
        _publish(tmp, target)
    except ImageIOError:
        tmp.unlink(missing_ok=True)
        raise
    except OSError as exc:  # ENOSPC, EFBIG, EACCES while writing or publishing
        tmp.unlink(missing_ok=True)
        raise ImageIOError(f"{target}: cannot write ({exc.strerror or exc}); check free space "
                           "and permissions") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_path(directory)
    return target


def _checked_pixels(target: Path, ext: str, pixels) -> np.ndarray | RowBands:
    """``pixels`` as a (row, col, ch) array (or the RowBands given), checked against what
    ``ext`` stores."""
    if isinstance(pixels, RowBands):
        arr = None
        shape, dtype = tuple(pixels.shape), np.dtype(pixels.dtype)
        if len(shape) != 3 or pixels.rows < 1:
            raise ImageIOError(f"{target}: RowBands must be (row, col, ch) in bands of >= 1 row, "
                               f"got shape {shape} and {pixels.rows} rows")
    else:
        arr = np.asarray(pixels)
        if arr.ndim == 2:
            arr = arr[:, :, None]
        shape, dtype = arr.shape, arr.dtype
    if len(shape) != 3 or shape[2] not in (1, 2, 3, 4) or shape[0] < 1 or shape[1] < 1:
        raise ImageIOError(
            f"{target}: pixels must be (row, col) or (row, col, 1|3|4), got shape {shape}"
        )
    if dtype.name not in _WRITE_DTYPES[ext]:
        raise ImageIOError(
            f"{target}: {ext} stores {' or '.join(_WRITE_DTYPES[ext])}, got {dtype}; convert first"
        )
    if arr is None:
        return dataclasses.replace(pixels, shape=shape, dtype=dtype)
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ImageIOError(f"{target}: pixels contain NaN or infinity")
    return arr


def _output_spec(oiio, ext: str, shape, dtype: np.dtype, metadata, quality: int):
    """The ImageSpec of a file :func:`write_image` writes: size, type, metadata, compression."""
    typedesc = {"uint8": oiio.UINT8, "uint16": oiio.UINT16}.get(dtype.name, oiio.FLOAT)
    spec = oiio.ImageSpec(shape[1], shape[0], shape[2], typedesc)
    meta = dict(metadata or {})
    if meta:
        spec.attribute("ImageDescription", json.dumps(to_jsonable(meta), sort_keys=True))
        for key, value in meta.items():
            if isinstance(value, (str, int, float)) and not isinstance(value, bool):
                spec.attribute(f"focusd:{key}", value)
    if ext in (".jpg", ".jpeg"):
        spec.attribute("Compression", f"jpeg:{int(quality)}")
    if ext == ".exr":
        spec.attribute("compression", "zip")
    if ext == ".png":
        # zlib level 2 and the "up" filter on every row instead of libpng's defaults (level 6,
        # a filter chosen per row): a 960x640 composite writes in 0.04-0.07 s instead of
        # 0.2-0.4 s, for a file 7 % larger; the pixels are the same (PNG is lossless)
        spec.attribute("png:compressionLevel", PNG_COMPRESSION_LEVEL)
        spec.attribute("png:filter", PNG_FILTER_UP)
    if ext in (".tif", ".tiff"):
        # LZW, not OpenImageIO's default deflate: a 12 MP 16-bit composite writes in 1.0 s
        # instead of 4.3 s and reads twice as fast, for a file 13 % larger.
        spec.attribute("compression", "lzw")
    return spec


def _encode(out, pixels: np.ndarray | RowBands, target: Path) -> bool:
    """Encode ``pixels`` into the open ImageOutput ``out``; a RowBands' next band is made on
    a worker thread while the encoder works on the current one."""
    if not isinstance(pixels, RowBands):
        return bool(out.write_image(np.ascontiguousarray(pixels)))
    h, w, c = pixels.shape

    def band(y0: int) -> np.ndarray:
        y1 = min(h, y0 + pixels.rows)
        rows = np.ascontiguousarray(pixels.band(y0, y1), dtype=pixels.dtype)
        if rows.shape != (y1 - y0, w, c):
            raise ImageIOError(f"{target}: band {y0}:{y1} is {rows.shape}, expected "
                               f"{(y1 - y0, w, c)}")
        if rows.dtype.kind == "f" and not np.all(np.isfinite(rows)):
            raise ImageIOError(f"{target}: pixels contain NaN or infinity")
        return rows

    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="encode-band") as pool:
        starts = range(0, h, pixels.rows)
        ahead = pool.submit(band, 0)
        for k, y0 in enumerate(starts):
            rows = ahead.result()
            if k + 1 < len(starts):
                ahead = pool.submit(band, starts[k + 1])
            if not out.write_scanlines(y0, y0 + rows.shape[0], 0, rows):
                return False
    return True


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, overwrite: bool = True) -> Path:
    """Write a small file (JSON, text) atomically: temp sibling, fsync, rename."""
    target = Path(path)
    if target.exists() and not overwrite:
        raise ImageIOError(f"{target}: already exists")
    directory = target.parent if str(target.parent) else Path(".")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        _publish(Path(tmp_name), target)
    except ImageIOError:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    except OSError as exc:
        Path(tmp_name).unlink(missing_ok=True)
        raise ImageIOError(f"{target}: cannot write ({exc.strerror or exc}); check free space "
                           "and permissions") from exc
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    fsync_path(directory)
    return target


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Encode linear-light values (0..1, clipped) as 8-bit sRGB."""
    return (np.clip(linear_to_srgb(linear), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def linear_to_srgb(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1), float in, float32 out; input clipped at 0."""
    x = np.clip(np.asarray(linear, dtype=np.float32), 0.0, None)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(
        np.float32
    )


def srgb_to_linear(encoded: np.ndarray) -> np.ndarray:
    """Inverse of :func:`linear_to_srgb` for values in 0..1 (float32 out)."""
    x = np.asarray(encoded, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4)).astype(np.float32)
