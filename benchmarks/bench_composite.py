"""Benchmark: quality and speed of focusd's compositing against the simulator's ground truth.

Quality (per scene, simulated with the thin-lens renderer):

* all-in-focus PSNR (dB, sRGB) against the pinhole truth, overall and in the band around depth
  edges (pixels within twice the local blur radius of a depth discontinuity), with and without
  halo correction, with the estimated depth and with the true depth;
* colour bleeding: the mean fraction of the local foreground colour mixed into background
  pixels of that band (0 = none; halos make it positive);
* halo violations of the final sensor map by the independent brute-force checker;
* reduced depth of field: PSNR against the renderer at the virtual f-number N*;
* baselines: the naive per-pixel argmax floor (focusd.pipeline.naive), and enfuse (hard mask, contrast only) if
  installed.

Speed: per-stage seconds for the whole pipeline (the fastest of 3 runs), megapixel-slices per
second, the time to re-composite a prepared stack and halo correction's share of it, peak
memory (tracemalloc peak of Python/numpy allocations, in a separate run because tracing slows
numpy's allocations, and the process's ru_maxrss). With ``--large``, 4608x2592x32 (12 MP, upscaled frames) runs in a
fresh subprocess per alignment mode, as the CLI and daemon run it (``copy=False``: aligned in
place), and reports wall and CPU seconds per stage, MP-slices/s with and without alignment,
and the subprocess's peak RSS relative to the raw stack. enfuse runs on the same stacks
(960x640 and 12 MP) for the side-by-side speed: TIFF writes + enfuse wall seconds, MP-slices/s and
its own peak RSS (skip it with ``--no-enfuse``).

Run::

    .venv/bin/python benchmarks/bench_composite.py                 # 960x640x32, two scenes
    .venv/bin/python benchmarks/bench_composite.py --large         # + 4608x2592x32 speed
    .venv/bin/python benchmarks/bench_composite.py --size 480x320 --slices 16 --scenes occluder
    .venv/bin/python benchmarks/bench_composite.py --depth-scale 0.5   # quality cost of 1/2 depth

Simulated stacks are cached in ``--cache`` (default: a folder in the system temp directory).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

from focusd.drivers.sim.render import RENDER_VERSION, simulate_stack
from focusd.drivers.sim.scene import SimOptics, make_scene
from focusd.pipeline import composite, halo, io, optics, process
from focusd.pipeline import quality as metrics

FOCUS_DPT = 1.25


# ---- metrics ---------------------------------------------------------------------------------


psnr = metrics.psnr
bleeding = metrics.bleeding


def edge_band(depth_dpt: np.ndarray, opt: SimOptics, *, jump_dpt: float = 0.2):
    """(band, near side, radius) of :func:`focusd.pipeline.quality.edge_band` for this camera,
    with the blur rate of a sensor focused at FOCUS_DPT."""
    a_px = opt.aperture_radius_mm() * opt.sensor_distance_mm(FOCUS_DPT) / 1000 / opt.pixel_pitch_mm
    return metrics.edge_band(depth_dpt, blur_px_per_dpt=a_px, jump_dpt=jump_dpt)


# ---- baselines -------------------------------------------------------------------------------


def argmax_laplacian(frames: np.ndarray, positions_dpt=None, focal_length_mm: float = 1.0) -> np.ndarray:
    """The floor: the naive per-pixel argmax exactly as the shared tool defines it
    (:func:`focusd.pipeline.naive.naive_argmax`: 5x5 box of the squared Laplacian of float
    luminance, slices aligned by the optics' magnification), as uint8 like the frames. Without
    positions (a light-field refocus, no breathing) the slices are taken as they are."""
    from focusd.pipeline.naive import naive_argmax

    positions = np.zeros(len(frames)) if positions_dpt is None else positions_dpt
    out = naive_argmax(frames, positions, focal_length_mm=focal_length_mm)
    return np.clip(np.rint(out * 255), 0, 255).astype(np.uint8)


def enfuse(frames: np.ndarray) -> np.ndarray | None:
    out = enfuse_timed(frames)
    return None if out is None else out[0]


def enfuse_timed(frames: np.ndarray):
    """enfuse (contrast weight, hard mask) on ``frames`` (Z, H, W, 3) uint8 RGB: (image, seconds
    to write the TIFFs, seconds enfuse ran, enfuse's peak RSS in MB or None), or None when enfuse
    is not installed. The TIFF round trip is part of enfuse's cost: it reads files."""
    exe = shutil.which("enfuse")
    if exe is None:
        return None
    timer = Path("/usr/bin/time").exists()  # GNU time: the child's own peak RSS
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        names = []
        for i, f in enumerate(frames):
            name = str(Path(tmp) / f"s{i:03d}.tif")
            cv2.imwrite(name, cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
            names.append(name)
        t_write = time.perf_counter() - t0
        out = str(Path(tmp) / "out.tif")
        cmd = [
            exe,
            "--exposure-weight=0",
            "--saturation-weight=0",
            "--contrast-weight=1",
            "--hard-mask",
            "--gray-projector=luminance",
            "-o",
            out,
            *names,
        ]
        rss_file = Path(tmp) / "rss"
        if timer:  # GNU time reports the child's own peak RSS (KB)
            cmd = ["/usr/bin/time", "-f", "%M", "-o", str(rss_file), *cmd]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        t_run = time.perf_counter() - t0
        rss_mb = float(rss_file.read_text().split()[-1]) / 1024 if timer else None
        img = cv2.imread(out, cv2.IMREAD_UNCHANGED)
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
        img = img.astype(np.uint8) if img.dtype == np.uint8 else (img / 257).astype(np.uint8)
        return img, t_write, t_run, rss_mb


# ---- data ------------------------------------------------------------------------------------


def cached(cache: Path, key: str, make):
    path = cache / f"r{RENDER_VERSION}_{key}.pkl"
    if path.exists():
        with path.open("rb") as fh:
            return pickle.load(fh)
    value = make()
    cache.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        pickle.dump(value, fh)
    return value


def breathing_aligned(frames, positions, f_mm, ref):
    """Thin-lens breathing correction (the truth's geometry), cubic like focusd's own warps:
    compositing alone and the peers get the same input."""
    s = np.asarray(optics.sensor_distance_mm(positions, f_mm))
    h, w = frames.shape[1:3]
    c = ((w - 1) / 2, (h - 1) / 2)
    out = np.empty_like(frames)
    for i in range(len(frames)):
        m = s[i] / s[ref]
        mat = np.array([[m, 0, (1 - m) * c[0]], [0, m, (1 - m) * c[1]]])
        out[i] = cv2.warpAffine(
            frames[i],
            mat,
            (w, h),
            flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
    return out, s


# ---- runs ------------------------------------------------------------------------------------


def quality(
    scene: str,
    opt: SimOptics,
    z: int,
    cache: Path,
    rows: list,
    *,
    use_enfuse: bool,
    overrides: dict | None = None,
):
    key = f"{scene}_{opt.width}x{opt.height}_{z}_{opt.f_number:g}"
    ss = cached(cache, key, lambda: simulate_stack(make_scene(scene), opt, np.linspace(0, 2.5, z)))
    truth = io.linear_to_srgb(np.clip(ss.allinfocus, 0, 1))
    band, near, radius = edge_band(ss.depth_dpt, opt)
    a = opt.aperture_radius_mm()

    def add(method, img, final_map=None):
        row = {
            "scene": scene,
            "method": method,
            "psnr": psnr(img, truth),
            "psnr_edge": psnr(img, truth, band),
            "psnr_off": psnr(img, truth, ~band),
            "bleed": bleeding(img, truth, near, band, radius),
            "viol": "",
        }
        if final_map is not None:
            v = halo.halo_violations(
                final_map, aperture_radius_mm=a, pixel_pitch_mm=opt.pixel_pitch_mm, rtol=1e-6
            )
            row["viol"] = v.n_violating_pairs
        rows.append(row)

    prepared = process.PreparedStack(ss.to_focal_stack(), preset_overrides=overrides)
    for on in (False, True):
        r = prepared.composite(mode="allfocus", halo_correction=on)
        add(f"focusd {'halo' if on else 'no-halo'}", r.image / 255, r.final_map if on else None)
    r = prepared.composite(mode="allfocus", halo_correction=True, halo_min_confidence=0.3)
    add("focusd halo, min confidence 0.3", r.image / 255, r.final_map)
    # compositing alone, with the TRUE depth
    aligned, s_slices = breathing_aligned(
        ss.frames, ss.lens_positions_dpt(), opt.focal_length_mm, ss.reference_index
    )
    s_hat = np.asarray(
        optics.sensor_distance_mm(ss.depth_dpt.astype(np.float64), opt.focal_length_mm)
    )
    add(
        "true depth no-halo",
        composite.composite(aligned, s_slices, s_hat, object_position=s_hat) / 255,
    )
    s_free = halo.halo_free_sensor_map(
        s_hat, aperture_radius_mm=a, pixel_pitch_mm=opt.pixel_pitch_mm
    )
    add(
        "true depth halo",
        composite.composite(aligned, s_slices, s_free, object_position=s_hat) / 255,
        s_free,
    )
    add("naive argmax (floor)", argmax_laplacian(ss.frames, ss.lens_positions_dpt(), opt.focal_length_mm) / 255)
    if use_enfuse:
        e = enfuse(aligned)
        if e is None:
            print("note: enfuse not installed (apt-get install enfuse); baseline skipped")
        else:
            add("enfuse hard-mask", e / 255)
    # reduced depth of field: k = 1 (N* = N/2) focused at FOCUS_DPT, vs the renderer at N*
    n_star = opt.f_number / 2
    wide = cached(
        cache,
        f"{key}_wide_{FOCUS_DPT:g}_{n_star:g}",
        lambda: simulate_stack(
            make_scene(scene), opt, [FOCUS_DPT], f_numbers=[n_star], noise=False
        ),
    )
    wt, _ = breathing_aligned(
        np.concatenate([wide.frames, ss.frames[ss.reference_index : ss.reference_index + 1]]),
        [FOCUS_DPT, float(ss.lens_positions_dpt()[ss.reference_index])],
        opt.focal_length_mm,
        1,
    )
    wide_truth = wt[0] / 255
    for on in (False, True):
        r = prepared.composite(
            mode="reduced", focus_dpt=FOCUS_DPT, f_number_virtual=n_star, halo_correction=on
        )
        rows.append(
            {
                "scene": scene,
                "method": f"reduced f/{n_star:g} {'halo' if on else 'no-halo'}",
                "psnr": psnr(r.image / 255, wide_truth),
                "psnr_edge": float("nan"),
                "psnr_off": float("nan"),
                "bleed": float("nan"),
                "viol": "",
            }
        )
    nearest = int(np.argmin(np.abs(ss.lens_positions_dpt() - FOCUS_DPT)))
    rows.append(
        {
            "scene": scene,
            "method": f"reduced: stack slice at {FOCUS_DPT} dpt",
            "psnr": psnr(prepared.frames[nearest] / 255, wide_truth),
            "psnr_edge": float("nan"),
            "psnr_off": float("nan"),
            "bleed": float("nan"),
            "viol": "",
        }
    )
    return ss


HCI = (
    Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "stacks" / "hci-antinous-lf-16"
)


def real_hci(rows: list, *, use_enfuse: bool) -> None:
    """The HCI antinous light-field stack (no optics; true centre view and disparity)."""
    if not HCI.is_dir():
        print(f"note: {HCI} not present; real-stack rows skipped")
        return
    from focusd.pipeline.stack import read_stack

    stack = read_stack(HCI, glob="slice_*.png")
    gt = io.read_image(HCI / "allinfocus_gt_center_view.png")[0][..., :3].astype(np.float32) / 255
    disp = io.read_image(HCI / "gt_disparity.pfm")[0][..., 0]
    # band: within twice the blur radius of a disparity edge; that radius is the aperture
    # half-width (4 views) times the disparity jump, as a disc of equal second moment
    kernel = np.ones((3, 3), np.uint8)
    jump = cv2.dilate(disp, kernel) - cv2.erode(disp, kernel)
    edge = jump > 0.3
    dist, labels = cv2.distanceTransformWithLabels(
        (~edge).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    ys, xs = np.nonzero(edge)
    lut = np.zeros(labels.max() + 1, np.float32)
    lut[labels[ys, xs]] = 2 * 4 * 1.155 * jump[ys, xs]
    band = dist <= np.maximum(lut[labels], 1.0)
    radius = int(np.ceil(lut.max()))
    near = disp >= cv2.dilate(disp, np.ones((2 * radius + 1,) * 2, np.uint8)) - 0.3
    prepared = process.PreparedStack(stack)

    def add(method, img):
        rows.append(
            {
                "scene": "hci-antinous",
                "method": method,
                "psnr": psnr(img, gt),
                "psnr_edge": psnr(img, gt, band),
                "psnr_off": psnr(img, gt, ~band),
                "bleed": bleeding(img, gt, near, band, radius),
                "viol": "",
            }
        )

    for on in (False, True):
        r = prepared.composite(mode="allfocus", halo_correction=on)
        add(f"focusd {'halo' if on else 'no-halo'} (index units)", r.image / 255)
    r3 = prepared.composite(mode="allfocus", halo_correction=True, halo_min_confidence=0.3)
    add("focusd halo, min confidence 0.3", r3.image / 255)
    add("naive argmax (floor)", argmax_laplacian(stack.frames) / 255)
    add("best single slice", max((f / 255 for f in stack.frames), key=lambda f: psnr(f, gt)))
    if use_enfuse and (e := enfuse(stack.frames)) is not None:
        add("enfuse hard-mask", e / 255)
    print(
        f"note: hci-antinous blur growth measured {r.blur_per_step.px_per_step:.2f} px/slice "
        "(synthetic aperture: 1.72)"
    )


def speed(
    frames, positions, opt: SimOptics, label: str, rows: list, *, repeats: int = 5, align="auto"
):
    z, h, w = frames.shape[:3]
    mps = z * h * w / 1e6

    def run():
        prepared = process.PreparedStack(
            frames,
            positions,
            focal_length_mm=opt.focal_length_mm,
            f_number=opt.f_number,
            pixel_pitch_mm=opt.pixel_pitch_mm,
            align=align,
        )
        return prepared, prepared.composite(mode="allfocus")

    # Times: the fastest of 3 untraced runs (a shared machine: the least disturbed one);
    # tracemalloc slows numpy's many allocations by 10-20 %, so memory is a separate run.
    total = cpu = float("inf")
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        prepared, r_run = run()
        if time.perf_counter() - t0 < total:
            total, cpu, r = time.perf_counter() - t0, time.process_time() - c0, r_run
    del prepared
    tracemalloc.start()
    prepared, _ = run()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    wall, cpus, halo_shares = [], [], []
    for _ in range(repeats):
        t1, c1 = time.perf_counter(), time.process_time()
        rr = prepared.composite(
            mode="reduced", focus_dpt=FOCUS_DPT, f_number_virtual=opt.f_number / 2
        )
        wall.append(time.perf_counter() - t1)
        cpus.append(time.process_time() - c1)
        halo_shares.append(rr.timings["halo"] / wall[-1])
    t = r.timings
    rows.append(
        {
            "stack": label,
            "align": t["align"],
            "depth": t["depth"],
            "halo": t["halo"],
            "composite": t["composite"] + t["defocus"],
            "total": total,
            "cpu": cpu,
            "mps_per_s": mps / total,
            "mps_per_s_no_align": mps / (total - t["align"]),
            "recomposite": float(np.median(wall)),
            "recomposite_cpu": float(np.median(cpus)),
            "halo_share": t["halo"] / (t["composite"] + t["defocus"] + t["halo"]),
            "recomposite_halo_share": float(np.median(halo_shares)),
            "peak_mb": peak / 1e6,
            "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "load": os.getloadavg()[0],
            "model": f"{align}: {r.settings['alignment_model']}",
        }
    )

LARGE = (4608, 2592)


def current_rss() -> int:
    """Resident set size now (bytes), from /proc (Linux); 0 where unavailable."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return 0


def large_child(args) -> None:
    """In a fresh process: build the 12 MP stack slice by slice (the only stack-sized array),
    run PreparedStack(copy=False) + all-in-focus, print one JSON line (wall and CPU seconds
    per stage from the progress callback, peak RSS)."""
    rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # noqa: E731
    rss_start = rss()  # the interpreter and libraries, before any data
    w, h = (int(v) for v in args.size.lower().split("x"))
    opt = SimOptics.preset(args.camera, width=w, height=h)
    with (Path(args.cache) / f"{args.child_large}.pkl").open("rb") as fh:
        small = pickle.load(fh)
    positions = small.lens_positions_dpt()
    big = np.empty((len(small.frames), LARGE[1], LARGE[0], small.frames.shape[3]), np.uint8)
    for i, f in enumerate(small.frames):
        cv2.resize(f, LARGE, dst=big[i], interpolation=cv2.INTER_LINEAR)
    del small
    rss_ready = current_rss()  # interpreter, libraries and the stack, nothing else
    if args.align == "enfuse":
        done = enfuse_timed(big)
        if done is None:
            print(json.dumps({"enfuse": None}))
            return
        _, t_write, t_run, rss_mb = done
        print(
            json.dumps(
                {
                    "stack": f"{LARGE[0]}x{LARGE[1]}x{big.shape[0]}",
                    "enfuse": {"write": t_write, "run": t_run, "rss_mb": rss_mb},
                    "raw_bytes": big.nbytes,
                    "load": os.getloadavg()[0],
                }
            )
        )
        return
    marks: list = []

    def progress(stage, fraction):
        marks.append((stage, fraction, time.perf_counter(), time.process_time()))

    t0, c0 = time.perf_counter(), time.process_time()
    prepared = process.PreparedStack(
        big,
        positions,
        focal_length_mm=opt.focal_length_mm,
        f_number=opt.f_number,
        pixel_pitch_mm=opt.pixel_pitch_mm * w / LARGE[0],
        align=args.align,
        copy=False,
        progress=progress,
        preset_overrides=json.loads(args.overrides) if args.overrides else None,
    )
    r = prepared.composite(mode="allfocus")
    t1, c1 = time.perf_counter(), time.process_time()
    # stage boundaries: align -> depth (0.2) -> depth done (0.7) -> halo -> composite -> done
    at = {(m[0], m[1]): m[2:] for m in marks}
    d0, d1 = at[("depth", 0.2)], at[("depth", 0.7)]
    print(
        json.dumps(
            {
                "stack": f"{LARGE[0]}x{LARGE[1]}x{big.shape[0]}",
                "raw_bytes": big.nbytes,
                "rss_start": rss_start,
                "rss_ready": rss_ready,
                "rss_peak": rss(),
                "wall": {**r.timings, "total": t1 - t0},
                "cpu": {
                    "align": d0[1] - c0,
                    "depth": d1[1] - d0[1],
                    "after_depth": c1 - d1[1],
                    "total": c1 - c0,
                },
                "wall_align": d0[0] - t0,
                "model": f"{args.align}: {r.settings['alignment_model']}",
                "notes": r.settings["notes"],
                "load": os.getloadavg()[0],
            }
        )
    )


def large_speed(args, key: str, align: str, rows: list) -> None:
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child-large",
        key,
        "--align",
        align,
        "--size",
        args.size,
        "--camera",
        args.camera,
        "--cache",
        args.cache,
    ]
    if args.overrides:
        cmd += ["--overrides", args.overrides]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    rows.append(json.loads(out.strip().splitlines()[-1]))


def print_large(rows: list) -> None:
    print(
        "\n12 MP in a fresh process, copy=False (aligned in place) as the CLI/daemon run it; "
        "wall and CPU s; MPs/s = MP-slices per wall second (proc = depth+confidence+halo+"
        "composite, i.e. w/o alignment); per CPU-s = the same per CPU second; "
        "RSS/raw = the process's peak RSS over the raw stack; pipe/raw = (raw stack + what the "
        "pipeline added to the RSS it started from) over the raw stack"
    )
    print(
        f"{'stack':<16} {'align':>6} {'a.cpu':>6} {'depth':>6} {'d.cpu':>6} {'halo':>6} "
        f"{'comp':>6} {'rest.cpu':>8} {'total':>7} {'cpu':>7} {'al MPs/s':>8} "
        f"{'proc MPs/s':>10} {'per CPU-s':>9} {'rawMB':>6} {'peakMB':>6} {'RSS/raw':>7} "
        f"{'pipe/raw':>8} {'load':>5} model"
    )
    for r in rows:
        if "enfuse" in r:
            e = r["enfuse"]
            if e is None:
                print("enfuse: not installed (apt-get install enfuse); skipped")
                continue
            z, hh, ww = (int(v) for v in r["stack"].split("x")[::-1])
            total = e["write"] + e["run"]
            rss = "n/a" if e["rss_mb"] is None else f"{e['rss_mb']:.0f}"
            ratio = "n/a" if e["rss_mb"] is None else f"{e['rss_mb'] * 2**20 / r['raw_bytes']:.2f}"
            print(
                f"{r['stack']:<16} enfuse (hard mask, same stack): TIFF writes {e['write']:.2f} s + "
                f"enfuse {e['run']:.2f} s = {total:.2f} s wall, "
                f"{z * hh * ww / 1e6 / total:.1f} MP-slices/s, enfuse peak RSS {rss} MB "
                f"({ratio}x the raw stack), load {r['load']:.1f}"
            )
            continue
        w, c = r["wall"], r["cpu"]
        z, hh, ww = (int(v) for v in r["stack"].split("x")[::-1])
        mps = z * hh * ww / 1e6
        proc_wall = w["total"] - w["align"]
        proc_cpu = c["total"] - c["align"]
        raw = r["raw_bytes"]
        # no alignment ran (align="none"): no rate to report
        align_rate = f"{mps / w['align']:.1f}" if w["align"] > 0.05 else "-"
        print(
            f"{r['stack']:<16} {w['align']:6.2f} {c['align']:6.2f} {w['depth']:6.2f} "
            f"{c['depth']:6.2f} {w['halo']:6.2f} {w['composite'] + w['defocus']:6.2f} "
            f"{c['after_depth']:8.2f} {w['total']:7.2f} {c['total']:7.2f} "
            f"{align_rate:>8} {mps / proc_wall:10.1f} "
            f"{mps / proc_cpu:9.1f} {raw / 2**20:6.0f} {r['rss_peak'] / 2**20:6.0f} "
            f"{r['rss_peak'] / raw:7.2f} {(raw + r['rss_peak'] - r['rss_ready']) / raw:8.2f} "
            f"{r['load']:5.1f} {r['model']}; {'; '.join(r['notes'])}"
        )


def vs_baselines(rows: list) -> None:
    """focusd halo minus the naive argmax floor and minus enfuse, per scene (dB)."""
    print("\nfocusd halo vs the baselines (dB; + = focusd better): overall / edge band / off band")
    for scene in dict.fromkeys(r["scene"] for r in rows):
        mine = [r for r in rows if r["scene"] == scene and r["method"].startswith("focusd halo")]
        if not mine:
            continue
        m = mine[0]
        for base in ("naive argmax (floor)", "enfuse hard-mask"):
            b = [r for r in rows if r["scene"] == scene and r["method"] == base]
            if b:
                b = b[0]
                print(
                    f"{scene:<13} vs {base:<17} {m['psnr'] - b['psnr']:+6.2f} "
                    f"{m['psnr_edge'] - b['psnr_edge']:+6.2f} {m['psnr_off'] - b['psnr_off']:+6.2f}"
                )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenes", default="occluder,layers")
    ap.add_argument("--size", default="960x640")
    ap.add_argument("--slices", type=int, default=32)
    ap.add_argument("--camera", default="dslr", choices=SimOptics.PRESETS)
    ap.add_argument("--f-number", type=float, help="override the camera's f-number")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "focusd-bench-cache"))
    ap.add_argument(
        "--large", action="store_true", help="also time 4608x2592x32 (upscaled frames, subprocess)"
    )
    ap.add_argument("--no-enfuse", action="store_true")
    ap.add_argument("--speed-only", action="store_true", help="skip the quality table")
    ap.add_argument("--no-hci", action="store_true", help="skip the real HCI stack")
    ap.add_argument(
        "--depth-scale", type=float, help="preset override: depth from focus at this resolution"
    )
    ap.add_argument("--overrides", help="preset overrides as JSON, e.g. '{\"depth_max_mp\": 3}'")
    ap.add_argument("--child-large", help=argparse.SUPPRESS)
    ap.add_argument("--align", default="auto", help=argparse.SUPPRESS)
    args = ap.parse_args()
    overrides = json.loads(args.overrides) if args.overrides else {}
    if args.depth_scale:
        overrides["depth_scale"] = args.depth_scale
    args.overrides = json.dumps(overrides) if overrides else None
    if args.child_large:
        large_child(args)
        return
    w, h = (int(v) for v in args.size.lower().split("x"))
    opt = SimOptics.preset(args.camera, width=w, height=h)
    if args.f_number:
        opt = SimOptics(
            opt.focal_length_mm,
            args.f_number,
            opt.pixel_pitch_mm,
            w,
            h,
            opt.lens_min_dpt,
            opt.lens_max_dpt,
            opt.model,
        )
    cache = Path(args.cache)

    qrows: list = []
    last = None
    last_key = None
    for scene in args.scenes.split(","):
        key = f"{scene}_{opt.width}x{opt.height}_{args.slices}_{opt.f_number:g}"
        last_key = key
        if args.speed_only:
            last = cached(
                cache,
                key,
                lambda s=scene: simulate_stack(
                    make_scene(s), opt, np.linspace(0, 2.5, args.slices)
                ),
            )
            continue
        last = quality(
            scene,
            opt,
            args.slices,
            cache,
            qrows,
            use_enfuse=not args.no_enfuse,
            overrides=overrides or None,
        )
    if not args.speed_only and not args.no_hci:
        real_hci(qrows, use_enfuse=not args.no_enfuse)
    if qrows:
        print(
            f"\nQuality: {opt.model} f/{opt.f_number:g}, {w}x{h}x{args.slices}, PSNR dB vs the "
            "simulator (hci-antinous: vs its pinhole centre view) (edge = band of 2x blur radius "
            "around depth edges, off = the rest; bleed = fraction of foreground colour)"
            + (f"; preset overrides {overrides}" if overrides else "")
        )
        print(
            f"{'scene':<13} {'method':<32} {'PSNR':>6} {'edge':>6} {'off':>6} {'bleed':>6} "
            f"{'halo viol.':>10}"
        )
        for r in qrows:
            print(
                f"{r['scene']:<13} {r['method']:<32} {r['psnr']:6.2f} {r['psnr_edge']:6.2f} "
                f"{r['psnr_off']:6.2f} {r['bleed']:6.3f} {r['viol']!s:>10}"
            )
        vs_baselines(qrows)

    srows: list = []
    for align in ("auto", "optics"):
        speed(
            last.frames,
            last.lens_positions_dpt(),
            opt,
            f"{w}x{h}x{args.slices}",
            srows,
            align=align,
        )
    print(
        "\nSpeed (wall s unless noted; MP-slices/s = width*height*slices/1e6 / total; recomp = a new"
        " C* on a PreparedStack, wall and CPU s; halo% = halo / (defocus + halo + gather) of the"
        " all-in-focus run, r.halo% = halo / the whole recomposite; times are the fastest of 3"
        " untraced runs, peakMB a separate traced run; load = 1-min load average)"
    )
    print(
        f"{'stack':<16} {'align':>6} {'depth':>6} {'halo':>6} {'comp':>6} {'total':>7} {'cpu':>7} "
        f"{'MPs/s':>6} {'w/o al':>6} {'recomp':>6} {'r.cpu':>6} {'halo%':>5} {'r.halo%':>7} "
        f"{'peakMB':>7} "
        f"{'rssMB':>6} {'load':>5} model"
    )
    for r in srows:
        print(
            f"{r['stack']:<16} {r['align']:6.2f} {r['depth']:6.2f} {r['halo']:6.3f} "
            f"{r['composite']:6.3f} {r['total']:7.2f} {r['cpu']:7.2f} {r['mps_per_s']:6.1f} "
            f"{r['mps_per_s_no_align']:6.1f} {r['recomposite']:6.3f} {r['recomposite_cpu']:6.3f} "
            f"{100 * r['halo_share']:5.1f} {100 * r['recomposite_halo_share']:7.1f} "
            f"{r['peak_mb']:7.0f} {r['maxrss_mb']:6.0f} "
            f"{r['load']:5.1f} {r['model']}"
        )
    if not args.no_enfuse and (done := enfuse_timed(last.frames)) is not None:
        _, t_write, t_run, rss_mb = done
        z, hh, ww = last.frames.shape[:3]
        print(
            f"{w}x{h}x{args.slices:<8} enfuse (hard mask, same frames): TIFF writes {t_write:.2f} s"
            f" + enfuse {t_run:.2f} s = {t_write + t_run:.2f} s wall, "
            f"{z * hh * ww / 1e6 / (t_write + t_run):.1f} MP-slices/s, enfuse peak RSS "
            f"{'n/a' if rss_mb is None else f'{rss_mb:.0f}'} MB"
        )
    if args.large:
        lrows: list = []
        for align in ("auto", "optics", "none") + (() if args.no_enfuse else ("enfuse",)):
            large_speed(args, last_key, align, lrows)
        print_large(lrows)


if __name__ == "__main__":
    main()
