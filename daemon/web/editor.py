"""The in-RAM edit session of the web client: one job's stack prepared once, edited many times.

An :class:`EditSession` holds a job's stack as a :class:`~focusd.pipeline.process.PreparedStack`
(alignment, depth and focus measures computed once) at full resolution for final renders, and a
second one at reduced resolution (the aligned frames downscaled, so nothing is re-registered) for
previews. Each edit then only recomputes the requested defocus ``C*``, the halo-free map (finals
only) and the gather.

A render request (:class:`RenderRequest`, parsed from the client's JSON) is built from two parts,
like the paper's interface (section 5.3):

* a *base* depth of field: all-in-focus (nothing given); a reduced depth of field focused at a
  point ``focus_xy`` (the depth at that pixel gives ``focus_dpt``, or, for a stack without
  optics, the slice ``focus_index`` it is sharpest in) or at ``focus_dpt``, with a virtual
  f-number ``f_number`` or the flip factor ``k``; or a *pilot* picked with pilot strokes
  (the range of depths they cover is kept sharp, :func:`focusd.pipeline.freeform.freeform_defocus`);
* *area edits*: focus strokes pull ``C*`` toward 0, defocus strokes push it toward the most blur
  the stack holds, spread over the objects they touch by the edge-aware markup filter of
  :mod:`focusd.pipeline.freeform`.

Stroke coordinates are always full-resolution pixels of the reference slice (the geometry of
every output); previews scale them. :class:`EditorPool` keeps a bounded number of sessions
(least recently used dropped first) and opens each job once even when several clients ask at the
same moment. Nothing here touches HTTP: :mod:`focusd.daemon.web.server` maps errors to status codes.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from focusd.daemon.output_images import depth_picture, preview_srgb8, value_scale
from focusd.pipeline.errors import FocusdError, StackError

QUALITIES = ("preview", "final")
_REQUEST_KEYS = {"quality", "focus", "focus_dpt", "f_number", "k", "strokes", "halo"}


class EditError(FocusdError, ValueError):
    """A render request is malformed or cannot be served for this stack (a client error)."""


ProgressFn = Callable[[str, dict[str, Any]], None]


def _finite(value: Any, name: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise EditError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or (positive and v <= 0):
        raise EditError(f"{name} must be a finite{' positive' if positive else ''} number, "
                        f"got {value!r}")
    return v


@dataclass(frozen=True)
class RenderRequest:
    """One edit, validated. Coordinates are full-resolution pixels ``(x, y)``.

    ``strokes`` are JSON-like dicts (``kind``, ``points``, ``radius_px``, ``strength``), checked
    against the image by :func:`focusd.pipeline.freeform.parse_strokes` when rendered.
    """

    quality: str = "preview"
    focus_xy: tuple[float, float] | None = None
    focus_dpt: float | None = None
    f_number: float | None = None
    k: float | None = None
    strokes: tuple[dict, ...] = ()
    halo: bool | None = None

    @classmethod
    def from_json(cls, data: Any, *, max_strokes: int = 64, max_points: int = 4096) -> RenderRequest:
        """Check a decoded JSON body; raises EditError naming the field and the fix."""
        if not isinstance(data, Mapping):
            raise EditError('the body must be a JSON object, e.g. {"quality": "preview"}')
        unknown = set(data) - _REQUEST_KEYS
        if unknown:
            raise EditError(f"unknown field(s) {', '.join(sorted(unknown))}; allowed: "
                            f"{', '.join(sorted(_REQUEST_KEYS))}")
        quality = data.get("quality", "preview")
        if quality not in QUALITIES:
            raise EditError(f"quality must be one of {', '.join(QUALITIES)}, got {quality!r}")
        focus_xy = None
        if data.get("focus") is not None:
            focus = data["focus"]
            if not isinstance(focus, (list, tuple)) or len(focus) != 2:
                raise EditError(f"focus must be [x, y] in image pixels, got {focus!r}")
            focus_xy = (_finite(focus[0], "focus x"), _finite(focus[1], "focus y"))
        focus_dpt = None
        if data.get("focus_dpt") is not None:
            focus_dpt = _finite(data["focus_dpt"], "focus_dpt")
            if focus_dpt < 0:
                raise EditError(f"focus_dpt must be >= 0 dioptres (0 = infinity), got {focus_dpt}")
        if focus_xy is not None and focus_dpt is not None:
            raise EditError("give focus ([x, y], the depth there is used) or focus_dpt, not both")
        f_number = None if data.get("f_number") is None else \
            _finite(data["f_number"], "f_number", positive=True)
        k = None if data.get("k") is None else _finite(data["k"], "k")
        if f_number is not None and k is not None:
            raise EditError("give f_number (virtual aperture) or k (flip factor), not both")
        from focusd.pipeline.process import check_reduced_request

        try:
            check_reduced_request(f_number_virtual=f_number, k=k)
        except StackError as exc:
            raise EditError(str(exc).replace("f_number_virtual", "f_number")) from None
        strokes = data.get("strokes", [])
        if not isinstance(strokes, list):
            raise EditError("strokes must be a list of {kind, points, radius_px, strength}")
        if len(strokes) > max_strokes:
            raise EditError(f"{len(strokes)} strokes; at most {max_strokes} are accepted "
                            "(http.max_strokes)")
        points = sum(len(s.get("points", ())) if isinstance(s, Mapping) and
                     isinstance(s.get("points"), list) else 0 for s in strokes)
        if points > max_points:
            raise EditError(f"{points} stroke points; at most {max_points} are accepted "
                            "(http.max_points; simplify the strokes)")
        halo = data.get("halo")
        if halo is not None and not isinstance(halo, bool):
            raise EditError(f"halo must be true, false or null, got {halo!r}")
        return cls(quality=quality, focus_xy=focus_xy, focus_dpt=focus_dpt, f_number=f_number,
                   k=k, strokes=tuple(strokes), halo=halo)


@dataclass
class Render:
    """One finished render.

    ``image`` (H, W, 3) uint8 sRGB; ``defocus_px`` (H, W) float32 requested ``C*`` in pixels of
    blur radius of that resolution (signed, Eq. 1; NaN-free); ``markup`` (H, W) float32 D in
    [-1, 1] or None without area strokes.
    """

    id: str
    quality: str
    image: np.ndarray
    defocus_px: np.ndarray
    markup: np.ndarray | None
    mode: str
    focus_dpt: float | None
    server_s: float
    timings: dict[str, float]
    settings: dict[str, Any]
    focus_index: float | None = None  # the focus as a slice number (stacks without optics)
    _encoded: dict[str, bytes] = field(default_factory=dict, repr=False)

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    def encoded(self, fmt: str = "jpeg", *, jpeg_quality: int = 90) -> bytes:
        """The image as JPEG or PNG bytes (cached)."""
        key = f"{fmt}:{jpeg_quality}"
        if key not in self._encoded:
            self._encoded[key] = encode_rgb(self.image, fmt, jpeg_quality=jpeg_quality)
        return self._encoded[key]

    def summary(self) -> dict[str, Any]:
        return {"render": self.id, "quality": self.quality, "mode": self.mode,
                "width": self.width, "height": self.height, "focus_dpt": self.focus_dpt,
                "focus_index": self.focus_index,
                "server_s": round(self.server_s, 4),
                "timings_s": {k: round(v, 4) for k, v in self.timings.items()}}


def encode_rgb(rgb: np.ndarray, fmt: str = "jpeg", *, jpeg_quality: int = 90) -> bytes:
    """(H, W, 3) or (H, W) uint8 RGB -> JPEG/PNG bytes in memory (for HTTP, never a file)."""
    import cv2

    img = np.ascontiguousarray(rgb[..., ::-1] if rgb.ndim == 3 else rgb)
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        raise EditError(f"format must be jpeg or png, got {fmt!r}")
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise EditError(f"could not encode a {img.shape} image as {fmt}")
    return buf.tobytes()


class EditSession:
    """One job's stack, prepared for interactive compositing.

    Parameters
    ----------
    job_id : str
    stack : FocalStack with at least 2 slices
    preset : pipeline preset for both resolutions ("preview" | "balanced" | "best")
    halo : bool or None
        Halo correction for final renders (None: the preset decides); previews never run it.
    preview_max_px : int
        Longest side of preview renders (the stack's own size when smaller).
    max_renders : int
        Finished renders kept for download and overlays (oldest dropped). Several clients
        editing one job share them, so keep enough that a render is not dropped before its
        client fetches it (12: about 80 MB at 960x640).
    progress : callable(kind, data), optional
        ``kind`` "session" while preparing, "render" while rendering; called from the thread
        doing the work.

    Construction does the heavy work (alignment and depth at both resolutions): call it in a
    worker thread. :meth:`render` is serialised per session (one edit at a time).
    """

    def __init__(self, job_id: str, stack, *, preset: str = "balanced", halo: bool | None = None,
                 preview_max_px: int = 480, max_renders: int = 12,
                 progress: ProgressFn | None = None):
        import cv2

        from focusd.pipeline.process import PreparedStack

        if len(stack) < 2:
            raise EditError(f"job {job_id}: a stack of {len(stack)} slice cannot be edited; "
                            "capture at least 2 slices")
        self.job_id = job_id
        self.halo = halo
        self.max_renders = max(1, int(max_renders))
        self._notify = progress or (lambda kind, data: None)
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._renders: OrderedDict[str, Render] = OrderedDict()
        self._markups: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._spreading: dict[tuple, concurrent.futures.Future] = {}
        self._markup_lock = threading.Lock()
        self._activity: dict[str, Any] = {"kind": "session", "job": job_id}
        self.color = stack.color
        self.dtype = stack.frames.dtype
        t0 = time.perf_counter()
        self.full = PreparedStack(stack, preset=preset, progress=self._on_stage)
        frames = self.full.frames
        z, h, w = frames.shape[:3]
        self.width, self.height = int(w), int(h)
        scale = min(1.0, float(preview_max_px) / max(w, h))
        if scale < 1.0:
            size = (max(2, round(w * scale)), max(2, round(h * scale)))
            small = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])
            if small.ndim == 3:
                small = small[..., None]
            self._report("session", stage="preview", fraction=0.8)
            # already aligned: the small stack shares the full one's geometry
            self.small = PreparedStack(
                small, self.full.lens_positions_dpt, focal_length_mm=self.full.focal_length_mm,
                f_number=self.full.f_number,
                pixel_pitch_mm=None if self.full.pixel_pitch_mm is None
                else self.full.pixel_pitch_mm * w / size[0],
                align="none", preset=preset, progress=self._on_stage)
            self.small.color = self.full.color
            self.preview_scale = size[0] / w
        else:
            self.small, self.preview_scale = self.full, 1.0
        self.preview_width = int(self.small.frames.shape[2])
        self.preview_height = int(self.small.frames.shape[1])
        # sharp guides for the markup spread (colour edges): all-in-focus without halo correction
        self._guide = {"final": self.full.composite(mode="allfocus", halo_correction=False).image}
        self._guide["preview"] = self._guide["final"] if self.small is self.full else \
            self.small.composite(mode="allfocus", halo_correction=False).image
        self.prepare_s = time.perf_counter() - t0
        positions = self.full.lens_positions_dpt
        self.near_dpt = None if positions is None else float(np.max(positions))
        self.far_dpt = None if positions is None else float(np.min(positions))
        self._report("session", stage="ready", fraction=1.0)

    # -- progress ---------------------------------------------------------------------------
    def _report(self, kind: str, **data) -> None:
        self._notify(kind, {"job": self.job_id, **data})

    def _on_stage(self, stage: str, fraction: float) -> None:
        act = dict(self._activity)
        kind = act.pop("kind")
        self._report(kind, **{k: v for k, v in act.items() if k != "job"}, stage=stage,
                     fraction=round(float(fraction), 3))

    # -- queries ----------------------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        p = self.full
        return {
            "job": self.job_id, "width": self.width, "height": self.height,
            "preview_width": self.preview_width, "preview_height": self.preview_height,
            "units": p.units, "physical": bool(p.physical), "f_number": p.f_number,
            "focal_length_mm": p.focal_length_mm, "pixel_pitch_mm": p.pixel_pitch_mm,
            "near_dpt": self.near_dpt, "far_dpt": self.far_dpt, "slices": int(len(p.rank)),
            "reference_index": int(p.reference_index), "prepare_s": round(self.prepare_s, 3),
            "preset": p.preset, "renders": list(self._renders),
        }

    def depth_at(self, x: float, y: float, *, radius_px: int = 3) -> float:
        """Depth (dpt, or slice index without optics) under full-resolution pixel (x, y): the
        median of the confident depths in a small window (a tap is never pixel-exact; see
        :meth:`~focusd.pipeline.process.PreparedStack.depth_at`)."""
        try:
            return self.full.depth_at(x, y, radius_px=radius_px)
        except StackError as exc:
            raise EditError(str(exc)) from None

    def render_by_id(self, render_id: str) -> Render | None:
        with self._lock:
            return self._renders.get(render_id)

    def latest(self, quality: str | None = None) -> Render | None:
        with self._lock:
            for r in reversed(self._renders.values()):
                if quality is None or r.quality == quality:
                    return r
        return None

    def depth_rgb(self) -> np.ndarray:
        d = self.full.depth
        if self.full.physical:
            return depth_picture(d.depth_dpt, self.near_dpt, self.far_dpt, style="grey")
        top = float(len(self.full.rank) - 1)
        near, far = (top, 0.0) if self.full.nearest_is_high else (0.0, top)
        return depth_picture(d.sorted_index, near, far, style="grey")

    # -- rendering --------------------------------------------------------------------------
    def render(self, request: RenderRequest) -> Render:
        """Composite one edit; raises EditError for requests this stack cannot serve."""
        from focusd.pipeline.errors import MissingOpticsError

        with self._lock:
            render_id = f"r{next(self._ids)}"
            self._activity = {"kind": "render", "job": self.job_id, "render": render_id,
                              "quality": request.quality}
            self._report("render", render=render_id, quality=request.quality, stage="start",
                         fraction=0.0)
            t0 = time.perf_counter()
            try:
                result = self._render(request, render_id)
            except (MissingOpticsError, StackError) as exc:
                self._report("render", render=render_id, quality=request.quality,
                             stage="failed", fraction=1.0, error=str(exc))
                raise EditError(str(exc)) from exc
            finally:
                self._activity = {"kind": "session", "job": self.job_id}
            result.server_s = time.perf_counter() - t0
            self._renders[render_id] = result
            while len(self._renders) > self.max_renders:
                self._renders.popitem(last=False)
            self._report("render", render=render_id, quality=request.quality, stage="done",
                         fraction=1.0, server_s=round(result.server_s, 4))
            return result

    def _strokes(self, request: RenderRequest, scale: float, shape: tuple[int, int]):
        from focusd.pipeline import freeform

        strokes = freeform.parse_strokes(list(request.strokes), shape=(self.height, self.width))
        if scale == 1.0:
            return strokes
        h, w = shape
        limit = np.array([w - 1, h - 1], np.float64)
        return [freeform.Stroke(s.kind, np.clip(s.points * scale, 0.0, limit),
                                max(0.5, s.radius_px * scale), s.strength) for s in strokes]

    def _markup(self, edits, quality: str, shape: tuple[int, int]) -> np.ndarray:
        """The spread markup D of these area strokes (cached: it depends on the strokes only,
        so moving the aperture slider after drawing does not spread again). A spread already
        running for the same strokes (a prefetch) is waited for, not repeated."""
        from focusd.pipeline import freeform

        key = (quality, tuple((s.kind, s.points.tobytes(), s.radius_px, s.strength)
                              for s in edits))
        with self._markup_lock:
            markup = self._markups.get(key)
            if markup is not None:
                self._markups.move_to_end(key)
                return markup
            running = self._spreading.get(key)
            if running is None:
                running = self._spreading[key] = concurrent.futures.Future()
                owner = True
            else:
                owner = False
        if not owner:
            return running.result()
        try:
            prepared = self.small if quality == "preview" else self.full
            raw, marked = freeform.rasterize_strokes(edits, shape)
            markup = freeform.spread_on(prepared, raw, marked, self._guide[quality])
        except BaseException as exc:
            with self._markup_lock:
                self._spreading.pop(key, None)
            running.set_exception(exc)
            raise
        with self._markup_lock:
            self._markups[key] = markup
            while len(self._markups) > 4:
                self._markups.popitem(last=False)
            self._spreading.pop(key, None)
        running.set_result(markup)
        return markup

    def prefetch_final_markup(self, request: RenderRequest) -> bool:
        """Spread the request's area strokes at full resolution ahead of the final render (call
        in a worker thread after a preview: the user reaches "Render final" later). Returns
        whether there was anything to spread; errors are left for the final render to report."""
        try:
            strokes = self._strokes(request, 1.0, (self.height, self.width))
        except StackError:
            return False
        edits = [s for s in strokes if s.kind != "pilot"]
        if not edits or len(edits) != len(strokes):
            return False  # pilot strokes go through freeform_defocus, which spreads itself
        try:
            self._markup(edits, "final", (self.height, self.width))
        except StackError:
            return False
        return True

    def _render(self, request: RenderRequest, render_id: str) -> Render:
        from focusd.pipeline import freeform

        preview = request.quality == "preview"
        prepared = self.small if preview else self.full
        scale = self.preview_scale if preview else 1.0
        h, w = prepared.shape[1:3]
        halo = False if preview else self.halo
        timings: dict[str, float] = {}
        strokes = self._strokes(request, scale, (h, w))
        pilot = [s for s in strokes if s.kind == "pilot"]
        edits = [s for s in strokes if s.kind != "pilot"]

        focus_dpt, focus_index = request.focus_dpt, None
        if request.focus_xy is not None:  # full-res depth: preview == final
            if self.full.physical:
                focus_dpt = self.depth_at(*request.focus_xy)
            else:  # a slice number: refocuses stacks without lens positions too
                focus_index = self.full.index_at(*request.focus_xy)
        reduced = (focus_dpt is not None or focus_index is not None) and not pilot
        f_number, k = request.f_number, request.k
        if reduced and f_number is None and k is None:
            if prepared.physical:
                f_number = prepared.f_number / 4.0
            else:
                k = 1.0

        markup = None
        t0 = time.perf_counter()
        if pilot:
            edit = freeform.freeform_defocus(prepared, strokes, pilot_image=self._guide[
                request.quality])
            timings["markup"] = time.perf_counter() - t0
            result = prepared.composite(mode="freeform", defocus_px=edit.defocus_px,
                                        halo_correction=halo)
            mode, requested, markup = "freeform", edit.defocus_px, edit.markup
        elif edits:
            # the base (all-in-focus, or the reduced depth of field of the last tap), then the
            # markup pushes its C* towards sharp or towards the most blur the stack holds
            if reduced:
                c0 = prepared.requested_defocus(mode="reduced", focus_dpt=focus_dpt,
                                                focus_index=focus_index,
                                                f_number_virtual=f_number, k=k)
            else:
                c0 = np.zeros((h, w))
            markup = self._markup(edits, request.quality, (h, w))
            far_end, near_end = freeform.stack_extremes_px(prepared)
            c_px = freeform.apply_markup(c0, markup, c_far_end=far_end, c_near_end=near_end)
            timings["markup"] = time.perf_counter() - t0
            result = prepared.composite(mode="freeform", defocus_px=c_px, halo_correction=halo)
            mode, requested = "freeform", c_px
        elif reduced:
            result = prepared.composite(mode="reduced", focus_dpt=focus_dpt,
                                        focus_index=focus_index, f_number_virtual=f_number,
                                        k=k, halo_correction=halo)
            mode, requested = "reduced", result.requested_defocus
            focus_dpt, focus_index = result.settings["focus_dpt"], result.settings["focus_index"]
        else:
            result = prepared.composite(mode="allfocus", halo_correction=halo)
            mode, requested = "allfocus", result.requested_defocus
        for stage in ("defocus", "halo", "composite"):
            timings[stage] = float(result.timings.get(stage, 0.0))
        t1 = time.perf_counter()
        image = preview_srgb8(result.image, self.color, value_scale(self.dtype))
        if image.ndim == 2 or image.shape[2] == 1:
            image = np.repeat(image.reshape(h, w, 1), 3, axis=2)
        timings["encode"] = time.perf_counter() - t1
        settings = dict(result.settings)
        settings.update(f_number_virtual=f_number, k=k, focus_dpt=focus_dpt,
                        focus_index=focus_index, strokes=len(strokes))
        return Render(id=render_id, quality=request.quality, image=image[..., :3],
                      defocus_px=np.nan_to_num(np.asarray(requested, np.float32)),
                      markup=markup, mode=mode, focus_dpt=focus_dpt, server_s=0.0,
                      timings=timings, settings=settings, focus_index=focus_index)


class EditorPool:
    """At most ``max_sessions`` :class:`EditSession` objects, one per job, opened on demand.

    ``load_stack(job_id) -> FocalStack`` finds the job's stack (RAM or disk) and raises
    :class:`EditError` (or another FocusdError) when the job cannot be edited. Thread-safe:
    concurrent :meth:`get` calls for the same job share one preparation.
    """

    def __init__(self, load_stack: Callable[[str], Any], *, max_sessions: int = 2,
                 session_options: Mapping[str, Any] | None = None,
                 progress: ProgressFn | None = None):
        self._load = load_stack
        self.max_sessions = max(1, int(max_sessions))
        self._options = dict(session_options or {})
        self._progress = progress
        self._lock = threading.Lock()
        self._sessions: OrderedDict[str, EditSession] = OrderedDict()
        self._opening: dict[str, threading.Event] = {}
        self._errors: dict[str, BaseException] = {}

    def cached(self, job_id: str) -> EditSession | None:
        with self._lock:
            session = self._sessions.get(job_id)
            if session is not None:
                self._sessions.move_to_end(job_id)
            return session

    def jobs(self) -> list[str]:
        with self._lock:
            return list(self._sessions)

    def get(self, job_id: str) -> EditSession:
        """The job's session, prepared now (blocking) if it is not open yet."""
        while True:
            with self._lock:
                session = self._sessions.get(job_id)
                if session is not None:
                    self._sessions.move_to_end(job_id)
                    return session
                waiting = self._opening.get(job_id)
                if waiting is None:
                    self._opening[job_id] = threading.Event()
                    break
            waiting.wait()
            with self._lock:
                error = self._errors.get(job_id)
            if error is not None and job_id not in self._sessions:
                raise error
        try:
            if self._progress:
                self._progress("session", {"job": job_id, "stage": "loading", "fraction": 0.0})
            stack = self._load(job_id)
            session = EditSession(job_id, stack, progress=self._progress, **self._options)
        except BaseException as exc:
            with self._lock:
                self._errors[job_id] = exc
                self._opening.pop(job_id).set()
            if self._progress:
                self._progress("session", {"job": job_id, "stage": "failed", "fraction": 1.0,
                                           "error": str(exc)})
            raise
        with self._lock:
            self._errors.pop(job_id, None)
            self._sessions[job_id] = session
            while len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)  # in-flight renders keep their reference
            self._opening.pop(job_id).set()
        return session

    def close(self, job_id: str) -> bool:
        with self._lock:
            return self._sessions.pop(job_id, None) is not None


def session_options_from(config) -> dict[str, Any]:
    """EditSession keyword arguments from the daemon configuration."""
    return {"preset": config.processing.preset, "halo": config.processing.halo,
            "preview_max_px": config.http.preview_max_px}


__all__ = ["EditError", "EditSession", "EditorPool", "Render", "RenderRequest", "encode_rgb",
           "session_options_from"]

