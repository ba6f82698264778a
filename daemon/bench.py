"""The speed-against-accuracy benchmark behind ``focusd bench``.

Simulated scenes with ground truth (:data:`SCENARIOS`) are run through the pipeline with one
processing knob changed at a time from the ``balanced`` preset (:func:`configurations`): the
processing resolution, the number of slices, the focus-measure window, the depth regulariser,
the depth map's resolution, the alignment model, halo correction (off, chessboard, octagonal,
exact Euclidean) and interpolation against nearest slice. Each run records the time of every
stage, megapixel-slices per second, the peak of traced memory, all-in-focus PSNR and SSIM
against the simulator's pinhole truth (overall and in the band around depth edges), the depth
RMSE in slice spacings, halo-bound violations, and how many slices hold in-focus content.
Peers (enfuse) run on the same stacks. :func:`pareto_front` picks the configurations no other
one beats on both time and quality; :func:`plot_pareto` draws them (OpenCV, no matplotlib).

Everything here is for measurement; nothing in the pipeline depends on it.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import pickle
import shutil
import subprocess
import tempfile
import time
import tracemalloc
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from focusd.pipeline import halo, io, optics, process, quality
from focusd.pipeline.errors import FocusdError

__all__ = [
    "CSV_FIELDS",
    "SCENARIOS",
    "BenchConfig",
    "Scenario",
    "configurations",
    "pareto_front",
    "plot_pareto",
    "run_bench",
    "run_large",
    "run_naive",
    "run_recorded",
    "score_scene",
    "simulated_scene",
    "upscaled",
    "simulate",
    "ssim",
    "summarise",
    "write_csv",
]


class BenchError(FocusdError, ValueError):
    """A benchmark request that cannot run (unknown scenario, bad size)."""


class PeerError(FocusdError, RuntimeError):
    """A peer program that is installed failed on a stack (its message says how)."""


# ---- scenarios ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Scenario:
    """A simulated stack: scene, camera and sweep range (dioptres), light level."""

    name: str
    scene: str
    camera: str
    far_dpt: float
    near_dpt: float
    exposure_scale: float = 1.0
    description: str = ""


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("occluder", "occluder", "dslr", 0.0, 2.5, description="layered occluder (halo case)"),
        Scenario("layers", "layers", "dslr", 0.0, 2.5, description="paper's DSLR, 28 mm f/4.5, 3 cut-outs"),
        Scenario("tilted", "tilted", "dslr", 0.0, 2.5, description="tilted plane 0.5-1.5 m"),
        Scenario("textureless", "textureless", "dslr", 0.0, 2.5, description="textureless wall"),
        Scenario("highlights", "highlights", "dslr", 0.0, 2.5, description="saturated point lights"),
        Scenario(
            "lowlight", "layers", "dslr", 0.0, 2.5, exposure_scale=0.08,
            description="layers at 8% exposure (noisy)",
        ),
        Scenario("macro", "macro", "picam3", 2.0, 10.0, description="picam3 f/1.8 close-up 10-50 cm"),
        Scenario("phone", "layers", "n900", 0.0, 20.0, description="Nokia N900 5.2 mm f/2.8, 5 cm-inf"),
    )
}

QUICK_SCENARIOS = ("occluder", "layers", "textureless", "macro")


def camera_optics(camera: str, width: int, height: int):
    """Simulator optics for a camera name: the sim presets plus the paper's phone (N900)."""
    from focusd.drivers.sim.scene import SimOptics

    if camera == "n900":
        # 5.2 mm f/2.8, 5.7 mm wide sensor (2592 px at 2.2 um), focus 5 cm to infinity
        return SimOptics(5.2, 2.8, 5.7 / width, width, height, 0.0, 20.0, "sim-nokia-n900")
    return SimOptics.preset(camera, width=width, height=height)


def simulate(scenario: Scenario, width: int, height: int, slices: int, *, cache: Path | None = None):
    """The scenario's SimulatedStack (far-to-near sweep), cached as a pickle in ``cache``."""
    from focusd.drivers.sim.render import RENDER_VERSION, simulate_stack
    from focusd.drivers.sim.scene import make_scene

    key = f"r{RENDER_VERSION}_{scenario.name}_{scenario.scene}_{scenario.camera}_{width}x{height}x{slices}_{scenario.exposure_scale:g}"
    path = None if cache is None else Path(cache) / f"{key}.pkl"
    if path is not None and path.exists():
        with path.open("rb") as fh:
            return pickle.load(fh)
    opt = camera_optics(scenario.camera, width, height)
    positions = np.linspace(scenario.far_dpt, scenario.near_dpt, slices)
    ss = simulate_stack(
        make_scene(scenario.scene), opt, positions, exposure_scale=scenario.exposure_scale
    )
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with tmp.open("wb") as fh:
            pickle.dump(ss, fh)
        tmp.replace(path)
    return ss


# ---- configurations ----------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchConfig:
    """One point of the trade-off: a preset plus the knobs changed from it.

    ``scale``: processing resolution (the stack is downscaled before the pipeline and the
    output upscaled for scoring); ``slice_step``: use every n-th slice (always keeping the
    nearest); ``depth``: extra ``depth_from_focus`` options; ``overrides``: preset settings
    (``depth_scale``, ``halo``, ``halo_metric``, ``align_size``); ``align``, ``interpolation``:
    as for :class:`~focusd.pipeline.process.PreparedStack` / ``composite``.
    """

    label: str
    preset: str = "balanced"
    scale: float = 1.0
    slice_step: int = 1
    align: str = "auto"
    interpolation: str = "auto"
    depth: dict = field(default_factory=dict)
    overrides: dict = field(default_factory=dict)

    def knobs(self) -> str:
        parts = [f"preset={self.preset}"]
        if self.scale != 1.0:
            parts.append(f"scale={self.scale:g}")
        if self.slice_step != 1:
            parts.append(f"slices=1/{self.slice_step}")
        if self.align != "auto":
            parts.append(f"align={self.align}")
        if self.interpolation != "auto":
            parts.append(f"interp={self.interpolation}")
        parts += [f"{k}={v}" for k, v in self.depth.items()]
        parts += [f"{k}={v}" for k, v in self.overrides.items()]
        return " ".join(parts)


def configurations(kind: str = "full") -> list[BenchConfig]:
    """The grid: presets, then one knob at a time from ``balanced``.

    ``kind``: "full" (every knob), "quick" (the main ones), "tiny" (three, for tests).
    """
    presets = [BenchConfig(name, preset=name) for name in process.PRESETS]
    if kind == "tiny":
        return [presets[0], BenchConfig("halo off", overrides={"halo": False}), presets[1]]
    quick = [
        *presets,
        BenchConfig("half resolution", scale=0.5),
        BenchConfig("half the slices", slice_step=2),
        BenchConfig("depth at 1/2", overrides={"depth_scale": 0.5}),
        BenchConfig("depth at 1/4", overrides={"depth_scale": 0.25}),
        BenchConfig("align optics", align="optics"),
        BenchConfig("halo off", overrides={"halo": False}),
        BenchConfig("halo chessboard", overrides={"halo_metric": "chessboard"}),
        BenchConfig("halo euclidean", overrides={"halo_metric": "euclidean"}),
        BenchConfig("nearest slice", interpolation="nearest"),
        BenchConfig("no regularisation", depth={"regularize": "none"}),
        BenchConfig(
            "fast: optics + depth 1/2 + chessboard",
            align="optics",
            overrides={"depth_scale": 0.5, "halo_metric": "chessboard"},
        ),
    ]
    if kind == "quick":
        return quick
    if kind != "full":
        raise BenchError(f"configuration set {kind!r} unknown: use full, quick or tiny")
    return [
        *quick,
        BenchConfig("quarter of the slices", slice_step=4),
        BenchConfig("quarter resolution", scale=0.25),
        BenchConfig("window 5", depth={"window": 5}),
        BenchConfig("window 15", depth={"window": 15}),
        BenchConfig("guided regularisation", depth={"regularize": "guided"}),
        BenchConfig("align none", align="none"),
        BenchConfig("align translation", align="translation"),
        BenchConfig("align similarity", align="similarity"),
        BenchConfig("align 256 px", overrides={"align_size": 256}),
        BenchConfig("align 1024 px", overrides={"align_size": 1024}),
        BenchConfig("bilinear warp", overrides={"warp_interpolation": "linear"}),
    ]


# ---- metrics -----------------------------------------------------------------------------------


ssim = quality.ssim


def _masked_mean(m: np.ndarray, mask: np.ndarray) -> float:
    return float(np.mean(m[mask])) if mask.any() else float("nan")


@dataclass
class _Truth:
    image: np.ndarray  # (H, W, 3) sRGB 0..1
    depth_dpt: np.ndarray
    band: np.ndarray
    spacing_dpt: float


def _truth(ss) -> _Truth:
    opt = ss.optics
    positions = ss.lens_positions_dpt()
    # the truth exposed like the frames (the simulator's nominal exposure is 10 ms)
    exposure = float(ss.info[0].get("exposure_us") or 10_000.0) / 10_000.0
    image = io.linear_to_srgb(np.clip(ss.allinfocus * exposure, 0, 1)).astype(np.float32)
    s_mid = optics.sensor_distance_mm(float(np.mean(positions)), opt.focal_length_mm)
    blur_px_per_dpt = optics.aperture_radius_mm(opt.focal_length_mm, opt.f_number) * s_mid / 1000
    band, _, _ = quality.edge_band(ss.depth_dpt, blur_px_per_dpt=blur_px_per_dpt / opt.pixel_pitch_mm)
    spacing = float(np.ptp(positions)) / max(1, positions.size - 1)
    return _Truth(image, ss.depth_dpt, band, spacing)


def _score(image01: np.ndarray, depth_dpt: np.ndarray, truth: _Truth, positions) -> dict[str, float]:
    s_map = ssim(image01, truth.image)
    lo, hi = float(np.min(positions)), float(np.max(positions))
    # a depth beyond the sweep can only be measured as its end
    true_depth = np.clip(truth.depth_dpt, lo, hi)
    errs = quality.depth_errors(depth_dpt, true_depth, truth.spacing_dpt)
    return {
        "psnr_db": quality.psnr(image01, truth.image),
        "psnr_edge_db": quality.psnr(image01, truth.image, truth.band),
        "ssim": float(np.mean(s_map)),
        "ssim_edge": _masked_mean(s_map, truth.band),
        "depth_rmse_slices": errs["rmse_slices"],
        "depth_off_by_1": errs["off_by_more_than_one"],
    }


# ---- one run -----------------------------------------------------------------------------------

CSV_FIELDS = [
    "stack", "scenario", "config", "knobs", "width", "height", "slices", "t_align_s", "t_depth_s",
    "t_defocus_s", "t_halo_s", "t_composite_s", "t_total_s", "t_cpu_s", "mps_per_s", "peak_mb", "psnr_db",
    "psnr_edge_db", "ssim", "ssim_edge", "depth_rmse_slices", "depth_off_by_1", "halo_violations",
    "slices_in_focus", "align_model", "notes",
]


def _prepare_input(ss, config: BenchConfig):
    frames = ss.frames
    positions = ss.lens_positions_dpt()
    opt = ss.optics
    pitch = opt.pixel_pitch_mm
    if config.slice_step > 1:
        # keep the reference slice (the truth's geometry: the middle of the sweep) and every
        # n-th one from it both ways, so that the thinned stack has the same reference
        from focusd.pipeline.align import reference_slice

        ref = reference_slice(positions)
        keep = np.arange(ref % config.slice_step, len(positions), config.slice_step)
        frames, positions = frames[keep], positions[keep]
        if reference_slice(positions) != int(np.flatnonzero(keep == ref)[0]):
            # an even count puts the thinned stack's middle elsewhere: drop an end slice
            keep = keep[1:] if keep[0] != ref else keep[:-1]
            frames, positions = ss.frames[keep], ss.lens_positions_dpt()[keep]
    if config.scale != 1.0:
        h, w = frames.shape[1:3]
        size = (max(8, round(w * config.scale)), max(8, round(h * config.scale)))
        frames = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])
        pitch = pitch * w / size[0]
    return frames, positions, pitch


def _timed_run(frames, positions, opt, pitch, config: BenchConfig, *, trace: bool = False):
    """One run: (prepared, result, seconds, CPU seconds, peak traced bytes or 0). Only a
    ``trace`` run traces memory: tracemalloc hooks every allocation and slows the run."""
    if trace:
        tracemalloc.start()
    t0, c0 = time.perf_counter(), time.process_time()
    prepared = process.PreparedStack(
        frames,
        positions,
        focal_length_mm=opt.focal_length_mm,
        f_number=opt.f_number,
        pixel_pitch_mm=pitch,
        align=config.align,
        preset=config.preset,
        depth_options=dict(config.depth),
        preset_overrides=dict(config.overrides),
    )
    result = prepared.composite(mode="allfocus", interpolation=config.interpolation)
    total, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = 0
    if trace:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return prepared, result, total, cpu, peak


def run_one(
    ss, config: BenchConfig, truth: _Truth | None = None, *, check_halo: bool = True,
    repeats: int = 1,
) -> dict[str, Any]:
    """Run one configuration on one simulated stack; a CSV row (see :data:`CSV_FIELDS`).
    With ``repeats`` > 1 the fastest run's times are kept (the machine may be shared); peak
    memory comes from one more run, traced (tracemalloc would slow the timed ones)."""
    truth = truth or _truth(ss)
    opt = ss.optics
    frames, positions, pitch = _prepare_input(ss, config)
    z, h, w = frames.shape[:3]
    best = None
    for _ in range(max(1, int(repeats))):
        run = _timed_run(frames, positions, opt, pitch, config)
        if best is None or run[2] < best[2]:
            best = run
    prepared, result, total, cpu, _ = best
    peak = _timed_run(frames, positions, opt, pitch, config, trace=True)[4]
    image = result.image / np.float32(255 if frames.dtype == np.uint8 else 65535)
    depth_map = result.depth_dpt
    th, tw = truth.image.shape[:2]
    if (h, w) != (th, tw):
        image = cv2.resize(image, (tw, th), interpolation=cv2.INTER_LINEAR)
        depth_map = cv2.resize(depth_map, (tw, th), interpolation=cv2.INTER_LINEAR)
    row: dict[str, Any] = {
        "scenario": ss.scene_name,
        "config": config.label,
        "knobs": config.knobs(),
        "width": w,
        "height": h,
        "slices": z,
        "t_align_s": result.timings.get("align", 0.0),
        "t_depth_s": result.timings.get("depth", 0.0),
        "t_defocus_s": result.timings.get("defocus", 0.0),
        "t_halo_s": result.timings.get("halo", 0.0),
        "t_composite_s": result.timings.get("composite", 0.0),
        "t_total_s": total,
        "t_cpu_s": cpu,
        "mps_per_s": z * h * w / 1e6 / total,
        "peak_mb": peak / 1e6,
        **_score(image, depth_map, truth, ss.lens_positions_dpt()),
        "halo_violations": "",
        "slices_in_focus": int(np.count_nonzero(prepared.depth.slices_used)),
        "align_model": result.settings.get("alignment_model"),
        "notes": "; ".join(result.settings.get("notes", [])),
    }
    if check_halo and result.settings.get("halo"):
        a = optics.aperture_radius_mm(opt.focal_length_mm, opt.f_number)
        v = halo.halo_violations(
            result.final_map, aperture_radius_mm=a, pixel_pitch_mm=pitch, rtol=1e-6,
            max_radius_px=24,
        )
        row["halo_violations"] = int(v.n_violating_pairs)
    return row


# ---- peers -------------------------------------------------------------------------------------


def _fastest(run: Callable[[], Any], repeats: int) -> tuple[Any, float]:
    """``run()``'s result and its fastest wall time over ``repeats`` calls (untraced, as
    focusd's own timed runs are)."""
    best, result = math.inf, None
    for _ in range(max(1, int(repeats))):
        t0 = time.perf_counter()
        result = run()
        best = min(best, time.perf_counter() - t0)
    return result, best


def _optics_aligned(ss) -> tuple[np.ndarray, float]:
    """The simulated stack warped by focusd's thin-lens breathing prediction with cubic
    interpolation (what the peers get, whatever the presets do), and the seconds that
    alignment took."""
    from focusd.pipeline.align import align_stack

    opt = ss.optics
    t0 = time.perf_counter()
    aligned, _ = align_stack(ss.frames, ss.lens_positions_dpt(), focal_length_mm=opt.focal_length_mm,
                             model="none", interpolation="cubic")
    return aligned, time.perf_counter() - t0


def run_enfuse(ss, truth: _Truth | None = None, *, workdir: Path | None = None,
               repeats: int = 1) -> dict[str, Any] | None:
    """enfuse (contrast-weighted hard mask, the usual focus-stacking recipe) on the stack
    aligned by focusd's thin-lens optics; None when enfuse is not installed, PeerError (with
    its stderr) when it fails."""
    exe = shutil.which("enfuse")
    if exe is None:
        return None
    truth = truth or _truth(ss)
    (aligned, _), align_s = _fastest(lambda: _optics_aligned(ss), repeats)
    z, h, w = aligned.shape[:3]
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        names = []
        for i, frame in enumerate(aligned):
            name = Path(tmp) / f"slice_{i:03d}.tif"
            io.write_image(name, frame.astype(np.uint16) * 257 if frame.dtype == np.uint8 else frame)
            names.append(str(name))
        out = Path(tmp) / "enfuse.tif"
        cmd = [
            exe, "--exposure-weight=0", "--saturation-weight=0", "--contrast-weight=1",
            "--hard-mask", "--gray-projector=luminance", "-o", str(out), *names,
        ]
        done, elapsed = _fastest(lambda: subprocess.run(cmd, capture_output=True, text=True), repeats)
        if done.returncode != 0:
            raise PeerError(f"enfuse failed (exit {done.returncode}): "
                            f"{(done.stderr or done.stdout).strip()[-400:] or 'no output'}")
        img, _ = io.read_image(out)
    image = quality.to_unit(img[..., :3])
    score = _score(image, np.full((h, w), np.nan, np.float32), truth, ss.lens_positions_dpt())
    return {
        "scenario": ss.scene_name,
        "config": "peer: enfuse hard-mask",
        "knobs": "enfuse --contrast-weight=1 --hard-mask (on optics-aligned slices)",
        "width": w,
        "height": h,
        "slices": z,
        "t_align_s": align_s,
        "t_depth_s": "",
        "t_defocus_s": "",
        "t_halo_s": "",
        "t_composite_s": elapsed,
        "t_total_s": elapsed + align_s,
        "t_cpu_s": "",
        "mps_per_s": z * h * w / 1e6 / (elapsed + align_s),
        "peak_mb": "",
        **score,
        "depth_rmse_slices": "",
        "depth_off_by_1": "",
        "halo_violations": "",
        "slices_in_focus": "",
        "align_model": "optics",
        "notes": "external process; peak memory not traced",
    }


def run_naive(ss, truth: _Truth | None = None, *, repeats: int = 1) -> dict[str, Any]:
    """The floor: the naive per-pixel argmax (:func:`focusd.pipeline.naive.naive_argmax`,
    bit-identical to the shared tool, 16-bit output) on the simulated stack."""
    from focusd.pipeline.naive import naive_argmax, to_uint16

    truth = truth or _truth(ss)
    frames = ss.frames
    z, h, w = frames.shape[:3]
    image, elapsed = _fastest(lambda: to_uint16(naive_argmax(
        frames, ss.lens_positions_dpt(), focal_length_mm=ss.optics.focal_length_mm)), repeats)
    score = _score(image / np.float32(65535), np.full((h, w), np.nan, np.float32), truth,
                   ss.lens_positions_dpt())
    return {
        "scenario": ss.scene_name, "config": "floor: naive argmax", "width": w, "height": h,
        "knobs": "5x5 squared Laplacian of sRGB luminance, per-pixel argmax (optics magnification)",
        "slices": z, "t_composite_s": elapsed, "t_total_s": elapsed,
        "mps_per_s": z * h * w / 1e6 / elapsed, **score, "depth_rmse_slices": "",
        "depth_off_by_1": "", "align_model": "optics", "notes": "the quality floor",
    }


def run_focusweave(ss, truth: _Truth | None = None, *, repeats: int = 1) -> dict[str, Any] | None:
    """focusweave (pip: Laplacian-pyramid fusion, its default sharpness 4) on the stack
    aligned by focusd's thin-lens optics; None when the package is not installed."""
    try:
        import focusweave
    except ImportError:
        return None
    truth = truth or _truth(ss)
    (aligned, _), align_s = _fastest(lambda: _optics_aligned(ss), repeats)
    z, h, w = aligned.shape[:3]
    identity = [np.eye(2, 3, dtype=np.float32) for _ in range(z)]
    fused, elapsed = _fastest(lambda: focusweave.stack_images(
        [np.ascontiguousarray(f) for f in aligned], identity, focusweave.compute_levels((h, w)), 4.0
    ), repeats)
    score = _score(quality.to_unit(fused[..., :3]), np.full((h, w), np.nan, np.float32), truth,
                   ss.lens_positions_dpt())
    total = elapsed + align_s
    return {
        "scenario": ss.scene_name, "config": "peer: focusweave", "width": w, "height": h,
        "knobs": "focusweave.stack_images, sharpness 4 (on optics-aligned slices)", "slices": z,
        "t_align_s": align_s, "t_composite_s": elapsed, "t_total_s": total,
        "mps_per_s": z * h * w / 1e6 / total, **score, "depth_rmse_slices": "",
        "depth_off_by_1": "", "align_model": "optics", "notes": "in-process native code",
    }


# ---- the whole benchmark -----------------------------------------------------------------------


def run_bench(
    scenarios: Sequence[str],
    *,
    width: int,
    height: int,
    slices: int,
    configs: Sequence[BenchConfig],
    cache: Path | None = None,
    peers: bool = True,
    check_halo: bool = True,
    repeats: int = 1,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Every configuration on every scenario (and the peers); a list of CSV rows."""
    say = progress or (lambda msg: None)
    unknown = [s for s in scenarios if s not in SCENARIOS]
    if unknown:
        raise BenchError(f"unknown scenario(s) {unknown}; choose from {', '.join(SCENARIOS)}")
    if width < 16 or height < 16 or slices < 2:
        raise BenchError(f"size {width}x{height}x{slices} too small: need >= 16x16 pixels, 2 slices")
    rows: list[dict[str, Any]] = []
    for name in scenarios:
        t0 = time.perf_counter()
        ss = simulate(SCENARIOS[name], width, height, slices, cache=cache)
        ss = dataclasses.replace(ss, scene_name=name)
        say(f"{name}: stack {width}x{height}x{slices} ready ({time.perf_counter() - t0:.1f} s)")
        truth = _truth(ss)
        stack = f"{width}x{height}x{slices}"
        for config in configs:
            row = {"stack": stack, **run_one(ss, config, truth, check_halo=check_halo, repeats=repeats)}
            rows.append(row)
            say(f"  {config.label:<38} {row['t_total_s']:6.2f} s  PSNR {row['psnr_db']:5.2f} dB")
        row = run_naive(ss, truth, repeats=repeats)
        rows.append({"stack": stack, **row})
        say(f"  {row['config']:<38} {row['t_total_s']:6.2f} s  PSNR {row['psnr_db']:5.2f} dB")
        if peers:
            for peer, missing in (
                (run_enfuse, "enfuse not installed (apt-get install enfuse): peer skipped"),
                (run_focusweave, "focusweave not installed (pip install focusweave): peer skipped"),
            ):
                try:
                    row = peer(ss, truth, repeats=repeats)
                except PeerError as exc:
                    say(f"  {exc}")
                    continue
                if row is None:
                    say(f"  {missing}")
                    continue
                rows.append({"stack": stack, **row})
                say(f"  {row['config']:<38} {row['t_total_s']:6.2f} s  PSNR {row['psnr_db']:5.2f} dB")
    return rows


# ---- recorded scenes with truth -----------------------------------------------------------------

SCENE_FIELDS = ["scene", "method", "psnr_db", "psnr_band_db", "psnr_rest_db", "geometry", "t_total_s"]


@dataclass
class RecordedScene:
    """A recorded stack with a pinhole all-in-focus truth, in the layout of the project's
    independent scenes: ``stack/`` (recorded-stack format) and ``truth/truth.json`` whose
    ``geometries`` name, per slice index, a 16-bit sRGB truth image and a depth-edge band
    (non-zero inside) in that slice's geometry."""

    name: str
    stack: Any  # FocalStack
    truths: dict[int, tuple[np.ndarray, np.ndarray]]  # slice -> (image (H, W, 3) sRGB 0..1, band)


def load_recorded_scene(folder: Path) -> RecordedScene:
    """Read a scene folder (see :class:`RecordedScene`); BenchError naming what is missing."""
    import json

    from focusd.pipeline.stack import read_stack

    folder = Path(folder)
    meta = folder / "truth" / "truth.json"
    if not (folder / "stack").is_dir() or not meta.is_file():
        raise BenchError(f"{folder}: a scene folder needs stack/ and truth/truth.json")
    try:
        geometries = json.loads(meta.read_text())["geometries"]
    except (ValueError, KeyError) as exc:
        raise BenchError(f"{meta}: no readable 'geometries' table ({exc})") from None
    truths = {}
    for index, g in geometries.items():
        image, _ = io.read_image(folder / "truth" / g["allfocus"])
        band, _ = io.read_image(folder / "truth" / g["band"])
        band = np.asarray(band)
        truths[int(index)] = (quality.to_unit(image[..., :3]), (band[..., 0] if band.ndim == 3 else band) > 0)
    return RecordedScene(folder.name, read_stack(folder / "stack"), truths)


def score_recorded(image01: np.ndarray, scene: RecordedScene) -> dict[str, Any]:
    """PSNR overall, in the band and off it, as the independent scorer measures it: sRGB in
    [0, 1] over the frame minus a 4 % border, in whichever truth geometry fits best (the image
    must be in one slice's exact geometry; nothing is resampled)."""
    best = None
    for index, (truth, band) in scene.truths.items():
        if truth.shape[:2] != image01.shape[:2]:
            raise BenchError(f"{scene.name}: image {image01.shape[:2]} vs truth {truth.shape[:2]}")
        h, w = truth.shape[:2]
        crop = np.zeros((h, w), bool)
        bh, bw = round(0.04 * h), round(0.04 * w)
        crop[bh:h - bh, bw:w - bw] = True
        e2 = ((np.clip(image01.astype(np.float64), 0, 1) - truth) ** 2).mean(axis=2)

        def psnr(mask, e2=e2):
            return 10 * math.log10(1 / max(float(e2[mask].mean()), 1e-12)) if mask.any() else float("nan")

        row = {"psnr_db": psnr(crop), "psnr_band_db": psnr(crop & band), "psnr_rest_db": psnr(crop & ~band),
               "geometry": f"slice_{index}"}
        if best is None or row["psnr_db"] > best["psnr_db"]:
            best = row
    return best


def simulated_scene(name: str, width: int, height: int, slices: int, *,
                    cache: Path | None = None) -> RecordedScene:
    """A bench scenario as a recorded scene: its stack and its truth in the reference
    (middle) slice's geometry, for :func:`score_scene`."""
    if name not in SCENARIOS:
        raise BenchError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")
    ss = simulate(SCENARIOS[name], width, height, slices, cache=cache)
    truth = _truth(ss)
    stack = ss.to_focal_stack()
    from focusd.pipeline.align import reference_slice

    ref = reference_slice(stack.lens_positions_dpt())
    return RecordedScene(name, stack, {ref: (truth.image, truth.band)})


def run_recorded(folder: Path, *, progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """:func:`score_scene` on the scene folder ``folder`` (see :class:`RecordedScene`)."""
    return score_scene(load_recorded_scene(folder), progress=progress)


def score_scene(scene: RecordedScene, *, peers: bool = True,
                progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """The naive floor, focusd's defaults with halo correction on and off, and focusweave (when
    installed and ``peers``, on the optics-aligned slices) on one scene with truth; rows of
    :data:`SCENE_FIELDS`, scored by :func:`score_recorded`."""
    from focusd.pipeline.align import align_stack
    from focusd.pipeline.naive import naive_argmax, to_uint16

    say = progress or (lambda msg: None)
    st = scene.stack
    cam = st.camera
    if cam.focal_length_mm is None:
        raise BenchError(f"{scene.name}: the stack records no focal length; the floor needs it")
    keep = [i for i, f in enumerate(st.info) if cam.f_number is None or abs(f.f_number - cam.f_number) < 1e-6]
    positions = np.array([st.info[i].lens_position_dpt for i in keep])
    frames = st.frames[keep]
    frames = frames[..., :3] if frames.shape[-1] >= 3 else frames[..., 0]
    unit = np.float32(65535 if st.frames.dtype == np.uint16 else 255 if st.frames.dtype == np.uint8 else 1)

    def as_srgb(image):  # a composite (frame units) as sRGB 0..1
        image = np.asarray(image, np.float32)[..., :3] / unit
        return image if st.color == "srgb" else io.linear_to_srgb(np.clip(image, 0, 1))
    rows = []

    def add(method, image01, seconds):
        rows.append({"scene": scene.name, "method": method, **score_recorded(image01, scene),
                     "t_total_s": seconds})
        r = rows[-1]
        say(f"  {scene.name:<18} {method:<28} {r['psnr_db']:6.2f} / {r['psnr_band_db']:6.2f} dB  "
            f"({seconds:.2f} s)")

    t0 = time.perf_counter()
    floor = to_uint16(naive_argmax(frames, positions, focal_length_mm=cam.focal_length_mm))
    add("floor: naive argmax", floor / np.float32(65535), time.perf_counter() - t0)
    t0 = time.perf_counter()
    prepared = process.PreparedStack(st)
    on = prepared.composite()
    t_on = time.perf_counter() - t0
    add("focusd", as_srgb(on.image), t_on)
    t0 = time.perf_counter()
    off = prepared.composite(halo_correction=False)
    add("focusd, halo off", as_srgb(off.image), time.perf_counter() - t0)
    try:
        import focusweave
    except ImportError:
        if peers:
            say("  focusweave not installed (pip install focusweave): peer skipped")
    else:
        if not peers:
            return rows
        t0 = time.perf_counter()
        aligned, _ = align_stack(frames, positions, focal_length_mm=cam.focal_length_mm, model="none",
                                 interpolation="cubic")
        h, w = aligned.shape[1:3]
        fused = focusweave.stack_images([np.ascontiguousarray(f) for f in aligned],
                                        [np.eye(2, 3, dtype=np.float32)] * len(aligned),
                                        focusweave.compute_levels((h, w)), 4.0)
        add("peer: focusweave", quality.to_unit(fused[..., :3]), time.perf_counter() - t0)
    return rows


def upscaled(ss, width: int, height: int):
    """The simulated stack and its truth resized to ``width`` x ``height`` (frames and
    all-in-focus bicubic, depth nearest), with the pixel pitch scaled to keep the sensor: a
    stand-in for a large capture when rendering one would take too long. Its content is
    smoother than a real capture at that size, so quality figures are optimistic; times are
    what matter."""
    from focusd.drivers.sim.render import with_size

    size = (int(width), int(height))
    frames = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_CUBIC) for f in ss.frames])
    return dataclasses.replace(
        ss,
        frames=frames,
        depth_dpt=cv2.resize(ss.depth_dpt, size, interpolation=cv2.INTER_NEAREST),
        allinfocus=cv2.resize(ss.allinfocus, size, interpolation=cv2.INTER_CUBIC),
        optics=with_size(ss.optics, *size),
    )


def run_large(
    scenario: str = "layers",
    *,
    width: int = 4608,
    height: int = 2592,
    slices: int = 32,
    render_width: int = 768,
    render_height: int = 432,
    configs: Sequence[BenchConfig] | None = None,
    cache: Path | None = None,
    progress: Callable[[str], None] | None = None,
    done: Callable[[], None] | None = None,
) -> list[dict[str, Any]]:
    """Time the presets on a 12-megapixel 32-slice stack (rendered smaller, upscaled);
    ``progress`` gets each result line, ``done`` is called as each configuration finishes."""
    say = progress or (lambda msg: None)
    configs = list(configs or [BenchConfig(name, preset=name) for name in process.PRESETS])
    ss = simulate(SCENARIOS[scenario], render_width, render_height, slices, cache=cache)
    ss = upscaled(dataclasses.replace(ss, scene_name=scenario), width, height)
    truth = _truth(ss)
    rows = []
    for config in configs:
        say(f"  {width}x{height}x{slices} {config.label} ...")
        row = {"stack": f"{width}x{height}x{slices}", **run_one(ss, config, truth, check_halo=False)}
        rows.append(row)
        say(f"  {config.label:<38} {row['t_total_s']:6.1f} s  PSNR {row['psnr_db']:5.2f} dB  "
            f"peak {row['peak_mb']:.0f} MB")
        if done is not None:
            done()
    return rows


def write_csv(rows: Sequence[dict[str, Any]], path: Path, *, fields: Sequence[str] = CSV_FIELDS) -> Path:
    """Write the rows (columns ``fields``) atomically (temp file, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(fields), extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(row.get(k, "")) for k in fields})
    tmp.replace(path)
    return path


def _fmt(v):
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return v


def summarise(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean over scenarios per configuration: time, MP-slices/s, peak MB, quality. Only
    configurations that ran on every scenario are compared."""
    scen = sorted({r["scenario"] for r in rows})
    by: dict[str, list] = {}
    for r in rows:
        by.setdefault(r["config"], []).append(r)
    out = []
    for label, rs in by.items():
        if len({r["scenario"] for r in rs}) != len(scen):
            continue

        def mean(key, rs=rs):
            vals = [float(r[key]) for r in rs if r.get(key) not in ("", None)]
            vals = [v for v in vals if math.isfinite(v)]
            return float(np.mean(vals)) if vals else float("nan")

        viol = [r["halo_violations"] for r in rs if r.get("halo_violations") not in ("", None)]
        out.append(
            {
                "config": label,
                "knobs": rs[0]["knobs"],
                "t_total_s": mean("t_total_s"),
                "mps_per_s": mean("mps_per_s"),
                "peak_mb": mean("peak_mb"),
                "psnr_db": mean("psnr_db"),
                "psnr_edge_db": mean("psnr_edge_db"),
                "ssim": mean("ssim"),
                "ssim_edge": mean("ssim_edge"),
                "depth_rmse_slices": mean("depth_rmse_slices"),
                "halo_violations": int(sum(viol)) if viol else "",
                "slices_in_focus": mean("slices_in_focus"),
                "slices": mean("slices"),
            }
        )
    front = set(pareto_front([(s["t_total_s"], s["psnr_db"]) for s in out]))
    for i, s in enumerate(out):
        s["pareto"] = i in front
    return out


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points (time, quality) that no other point beats: none is at least as
    fast and at least as good and strictly better in one. Sorted by time."""
    idx = [i for i, (t, q) in enumerate(points) if math.isfinite(t) and math.isfinite(q)]
    front = []
    for i in idx:
        ti, qi = points[i]
        dominated = any(
            (points[j][0] <= ti and points[j][1] >= qi) and (points[j][0] < ti or points[j][1] > qi)
            for j in idx
            if j != i
        )
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: points[i][0])


# ---- the plot ----------------------------------------------------------------------------------


def plot_pareto(summary: Sequence[dict[str, Any]], path: Path, *, title: str = "", size=(1200, 760)) -> Path:
    """Quality (mean all-in-focus PSNR, dB) against time (mean seconds per stack, log scale)
    for every configuration; the Pareto front joined and labelled, presets in blue, peers in
    orange. Written through :func:`focusd.pipeline.io.write_image` (8-bit PNG).

    Long because it is one drawing (axes, front, labels placed around each other, legend) whose
    steps all share the coordinate mapping and the list of boxes already taken."""
    w, h = size
    left, right, top, bottom = 90, 30, 60, 70
    img = np.full((h, w, 3), 255, np.uint8)
    pts = [(s["t_total_s"], s["psnr_db"]) for s in summary]
    good = [(t, q) for t, q in pts if math.isfinite(t) and math.isfinite(q) and t > 0]
    if not good:
        raise BenchError("nothing to plot: no finite time/quality pairs")
    ts, qs = [t for t, _ in good], [q for _, q in good]
    lt0, lt1 = math.log10(min(ts)) - 0.1, math.log10(max(ts)) + 0.15
    # an outlier far below the rest would flatten everything: show at most 8 dB, and draw
    # lower points on the bottom edge (as triangles)
    q1 = math.ceil(max(qs) + 0.3)
    q0 = max(math.floor(min(qs) - 0.3), q1 - 8)

    def xy(t, q):
        x = left + (math.log10(t) - lt0) / (lt1 - lt0) * (w - left - right)
        y = h - bottom - (max(q, q0) - q0) / (q1 - q0) * (h - top - bottom)
        return round(x), round(y)

    font = cv2.FONT_HERSHEY_SIMPLEX
    black, grey = (0, 0, 0), (200, 200, 200)
    # axes, grid, ticks
    for q in range(int(q0), int(q1) + 1):
        _, y = xy(10**lt0, q)
        cv2.line(img, (left, y), (w - right, y), grey, 1)
        cv2.putText(img, f"{q}", (left - 40, y + 5), font, 0.5, black, 1, cv2.LINE_AA)
    for e in range(math.floor(lt0), math.ceil(lt1) + 1):
        for m in (1, 2, 5):
            t = m * 10.0**e
            if not (10**lt0 <= t <= 10**lt1):
                continue
            x, _ = xy(t, q0)
            cv2.line(img, (x, top), (x, h - bottom), grey, 1)
            cv2.putText(img, f"{t:g}", (x - 12, h - bottom + 20), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), black, 1)
    placed_legend = (w - right - 180, h - bottom - 110, w - right, h - bottom)
    cv2.putText(img, "time per stack, s (log)", (w // 2 - 100, h - 20), font, 0.6, black, 1, cv2.LINE_AA)
    cv2.putText(img, "PSNR dB", (10, top - 15), font, 0.6, black, 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (left, 30), font, 0.6, black, 1, cv2.LINE_AA)
    # the front
    front = [i for i, s in enumerate(summary) if s.get("pareto")]
    front.sort(key=lambda i: summary[i]["t_total_s"])
    for a, b in zip(front, front[1:], strict=False):
        cv2.line(img, xy(*pts[a]), xy(*pts[b]), (40, 160, 40), 2, cv2.LINE_AA)
    placed: list[tuple[int, int, int, int]] = [placed_legend]  # boxes taken so far
    # labels in order of importance: presets, the front, peers, the rest
    def rank(i):
        c = summary[i]["config"]
        return (c not in process.PRESETS, not summary[i].get("pareto"), not c.startswith(("peer", "floor")), pts[i][0])

    order = sorted(range(len(summary)), key=rank)
    for i in order:
        s = summary[i]
        t, q = pts[i]
        if not (math.isfinite(t) and math.isfinite(q) and t > 0):
            continue
        peer = s["config"].startswith(("peer", "floor"))
        preset = s["config"] in process.PRESETS
        colour = (230, 120, 0) if peer else (0, 70, 220) if preset else (90, 90, 90)
        x, y = xy(t, q)
        radius = 7 if (preset or s.get("pareto")) else 5
        if q < q0:
            tri = np.array([[x - radius, y - 2 * radius], [x + radius, y - 2 * radius], [x, y]])
            cv2.fillPoly(img, [tri.astype(np.int32)], colour, cv2.LINE_AA)
            y -= 2 * radius
        else:
            cv2.circle(img, (x, y), radius, colour, -1, cv2.LINE_AA)
        if s.get("pareto"):
            cv2.circle(img, (x, y), radius + 3, (40, 160, 40), 2, cv2.LINE_AA)
        text = s["config"] + (f" ({q:.1f} dB)" if q < q0 else "")
        (tw, th), _ = cv2.getTextSize(text, font, 0.45, 1)
        # first free spot among right/left, above/below, then further out
        for dx, dy in ((10, -8), (10, 16), (-tw - 10, -8), (-tw - 10, 16), (10, -24), (10, 32),
                       (-tw - 10, -24), (-tw - 10, 32)):
            bx, by = x + dx, y + dy
            if bx + tw > w - right - 2 or bx < left + 2:
                continue
            box = (bx, by - th, bx + tw, by + 3)
            if not any(b[0] < box[2] and box[0] < b[2] and b[1] < box[3] and box[1] < b[3]
                       for b in placed):
                break
        else:
            continue  # no room: the point stays unlabelled (its row is in the CSV)
        placed.append(box)
        cv2.putText(img, text, (bx, by), font, 0.45, colour, 1, cv2.LINE_AA)
    legend = [((0, 70, 220), "preset"), ((230, 120, 0), "peer"), ((90, 90, 90), "one knob changed"),
              ((40, 160, 40), "Pareto front")]
    for k, (colour, text) in enumerate(legend):
        y = h - bottom - 90 + 20 * k
        cv2.circle(img, (w - right - 170, y - 4), 6, colour, -1, cv2.LINE_AA)
        cv2.putText(img, text, (w - right - 155, y), font, 0.45, black, 1, cv2.LINE_AA)
    from focusd.daemon.output_images import write_picture

    return write_picture(Path(path), img, kind="figure", overwrite=True)
