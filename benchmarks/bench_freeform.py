"""Benchmark: freeform depth of field, synthetic blur beyond the stack, focus-aperture blocks.

Cases, each on simulated stacks with ground truth (thin-lens renderer):

* ``freeform``: the "layers" scene; pilot strokes on the cup and the cat, then a defocus
  stroke on the cat. Time of the stroke -> C* step on a PreparedStack (the interactive part),
  of the halo-free composite, and of a preview composite (halo off); quality: sharpness drop
  inside the stroked object, largest change on the other objects, markup leak past the depth
  edges (95th percentile of D on the other objects), halo check of the final map.
* ``focus``: a focus stroke on the cat with the pilot on the cup: sharpness gain.
* ``beyond``: the "occluder" scene at f/2.8, virtual f/0.7 focused on the horse (the near end):
  background PSNR against the renderer at f/0.7, clamped vs synthetic blur.
* ``block``: the "occluder" scene as a focus-aperture block (f/1.4, 2.8, 5.6; constant
  exposure): edge-band PSNR against the pinhole truth and noise (against the same maps on a
  noise-free render), block vs the f/1.4 focal stack alone; halo check of both.

Columns: seconds, megapixel-slices per second (the stack's pixels x slices / seconds), peak
memory (tracemalloc, numpy allocations) and the quality figures. Also writes
``docs/img/fig10_block_scanline.png`` (the paper's Figure 10: sensor distance and aperture
radius along a scanline across a depth edge, with insets).

Run::

    .venv/bin/python benchmarks/bench_freeform.py                    # 480x320, 16 positions
    .venv/bin/python benchmarks/bench_freeform.py --size 240x160 --slices 8

Simulated stacks are cached in ``--cache`` (default: a folder in the system temp directory).
"""

from __future__ import annotations

import argparse
import pickle
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

from focusd.drivers.sim.render import (
    RENDER_VERSION,
    focus_aperture_grid,
    render_irradiance,
    simulate_stack,
)
from focusd.drivers.sim.scene import SimOptics, make_scene
from focusd.pipeline import blocks, freeform, halo, io, optics, process, quality, synthetic

REPO = Path(__file__).resolve().parents[1]
LAYERS = {"cup": 1000 / 600, "cat": 1.0, "rocket": 1000 / 1600, "background": 1000 / 3500}


def cached(cache: Path, key: str, make):
    path = cache / f"r{RENDER_VERSION}_{key}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    value = make()
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(value))
    return value


def measured(fn):
    tracemalloc.start()
    t0 = time.perf_counter()
    value = fn()
    seconds = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return value, seconds, peak


def inner(mask, r=4):
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * r + 1,) * 2, np.uint8)).astype(bool)


def scribble(kind, mask, scale):
    ys, xs = np.nonzero(inner(mask, max(6, int(6 * scale))))
    cy, cx = np.median(ys), np.median(xs)
    near = np.argsort((ys - cy) ** 2 + (xs - cx) ** 2)[
        : int(40 * scale**2) : max(1, int(8 * scale))
    ]
    points = [[float(xs[j]), float(ys[j])] for j in near]
    return {"kind": kind, "points": points, "radius_px": 3.0 * scale, "strength": 1.0}


def sharpness(image, mask):
    g = cv2.cvtColor(np.clip(image, 0, 255).astype(np.float32), cv2.COLOR_RGB2GRAY)
    g = cv2.GaussianBlur(g, (0, 0), 0.8)
    return float(np.mean(np.abs(cv2.Laplacian(g, cv2.CV_32F))[inner(mask)]))


def halo_ok(final_map, opt, f_number, max_radius_px=40):
    a = optics.aperture_radius_mm(opt.focal_length_mm, f_number)
    v = halo.halo_violations(
        final_map,
        aperture_radius_mm=a,
        pixel_pitch_mm=opt.pixel_pitch_mm,
        max_radius_px=max_radius_px,
    )
    return f"{v.worst_ratio:.3f}" + ("" if v.ok else f" ({v.n_violating_pairs} bad)")


def mpx_slices(frames, seconds):
    z, h, w = frames.shape[:3]
    return z * h * w / 1e6 / seconds


def case_freeform(opt, slices, cache, rows, scale):
    ss = cached(
        cache,
        f"layers-{opt.width}x{opt.height}-{slices}",
        lambda: simulate_stack(make_scene("layers"), opt, np.linspace(0, 2.5, slices), seed=1),
    )
    prepared, t_prep, m_prep = measured(lambda: process.PreparedStack(ss.to_focal_stack()))
    rows.append(
        {
            "case": "prepare (align + depth)",
            "s": t_prep,
            "mpx_s": mpx_slices(ss.frames, t_prep),
            "peak_mb": m_prep,
            "quality": "",
        }
    )
    masks = {n: np.abs(ss.depth_dpt - v) < 0.05 for n, v in LAYERS.items()}
    pilot_strokes = [scribble("pilot", masks["cup"], scale), scribble("pilot", masks["cat"], scale)]
    pilot_edit = freeform.freeform_defocus(prepared, pilot_strokes)
    pilot = prepared.composite(mode="freeform", defocus_mm=pilot_edit.defocus_mm)
    strokes = [*pilot_strokes, scribble("defocus", masks["cat"], scale)]
    edit, t_edit, m_edit = measured(lambda: freeform.freeform_defocus(prepared, strokes))
    result, t_comp, m_comp = measured(
        lambda: prepared.composite(
            mode="freeform",
            defocus_mm=edit.defocus_mm,
            halo_min_confidence=freeform.HALO_MIN_CONFIDENCE,
        )
    )
    _, t_prev, _ = measured(
        lambda: prepared.composite(
            mode="freeform", defocus_mm=edit.defocus_mm, halo_correction=False
        )
    )
    before = {n: sharpness(pilot.image, m) for n, m in masks.items()}
    after = {n: sharpness(result.image, m) for n, m in masks.items()}
    others = [n for n in masks if n != "cat"]
    change = max(abs(after[n] / before[n] - 1) for n in others)
    leak = max(float(np.percentile(edit.markup[inner(masks[n], 2)], 95)) for n in others)
    rows.append(
        {
            "case": "freeform: strokes -> C* (defocus cat)",
            "s": t_edit,
            "mpx_s": float("nan"),
            "peak_mb": m_edit,
            "quality": f"D median in cat {np.median(edit.markup[inner(masks['cat'])]):.2f}, "
            f"leak p95 {leak:.3f}",
        }
    )
    rows.append(
        {
            "case": "freeform: composite (halo on)",
            "s": t_comp,
            "mpx_s": mpx_slices(ss.frames, t_comp),
            "peak_mb": m_comp,
            "quality": f"cat sharpness -{100 * (1 - after['cat'] / before['cat']):.0f}%, others "
            f"<= {100 * change:.1f}%, halo ratio {halo_ok(result.final_map, opt, opt.f_number)}",
        }
    )
    rows.append(
        {
            "case": "freeform: preview (halo off)",
            "s": t_prev,
            "mpx_s": mpx_slices(ss.frames, t_prev),
            "peak_mb": float("nan"),
            "quality": "",
        }
    )
    # focus stroke on the cat, pilot on the cup
    p_cup = [scribble("pilot", masks["cup"], scale)]
    pilot2 = prepared.composite(
        mode="freeform", defocus_mm=freeform.freeform_defocus(prepared, p_cup).defocus_mm
    )
    edit2 = freeform.freeform_defocus(prepared, [*p_cup, scribble("focus", masks["cat"], scale)])
    r2 = prepared.composite(mode="freeform", defocus_mm=edit2.defocus_mm)
    af = prepared.composite(mode="allfocus")
    rows.append(
        {
            "case": "freeform: focus stroke (sharpen cat)",
            "s": float("nan"),
            "mpx_s": float("nan"),
            "peak_mb": float("nan"),
            "quality": f"cat sharpness {sharpness(pilot2.image, masks['cat']):.1f} -> "
            f"{sharpness(r2.image, masks['cat']):.1f} (all-in-focus {sharpness(af.image, masks['cat']):.1f})",
        }
    )


def to_reference(img, opt, s_from, s_ref):
    m = s_from / s_ref
    c = ((opt.width - 1) / 2, (opt.height - 1) / 2)
    mat = np.array([[m, 0, (1 - m) * c[0]], [0, m, (1 - m) * c[1]]])
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    return cv2.warpAffine(
        img, mat, (opt.width, opt.height), flags=flags, borderMode=cv2.BORDER_REPLICATE
    )


def case_beyond(opt, slices, cache, rows):
    import dataclasses

    opt = dataclasses.replace(opt, f_number=2.8)
    sc = make_scene("occluder")
    ss = cached(
        cache,
        f"occluder-f2.8-{opt.width}x{opt.height}-{slices}",
        lambda: simulate_stack(sc, opt, np.linspace(0, 2.5, slices), seed=4),
    )
    focus, n_virtual = 1000 / 450, 0.7
    truth = cached(
        cache,
        f"occluder-truth-f0.7-{opt.width}x{opt.height}",
        lambda: render_irradiance(sc, opt, focus, f_number=n_virtual),
    )
    truth = io.linear_to_srgb(
        np.clip(
            to_reference(truth, opt, opt.sensor_distance_mm(focus), opt.sensor_distance_mm(2.5)),
            0,
            1,
        )
    )
    prepared = process.PreparedStack(ss.to_focal_stack())
    r, t_comp, m_comp = measured(
        lambda: prepared.composite(mode="reduced", focus_dpt=focus, f_number_virtual=n_virtual)
    )
    extra, t_syn, m_syn = measured(lambda: synthetic.extend_blur(r, prepared))
    bg = ss.depth_dpt < 1.0
    rows.append(
        {
            "case": "beyond f/0.7: clamp",
            "s": t_comp,
            "mpx_s": mpx_slices(ss.frames, t_comp),
            "peak_mb": m_comp,
            "quality": f"background PSNR {quality.psnr(r.image / 255, truth, bg):.1f} dB",
        }
    )
    rows.append(
        {
            "case": "beyond f/0.7: + synthetic blur",
            "s": t_syn,
            "mpx_s": float("nan"),
            "peak_mb": m_syn,
            "quality": f"background PSNR {quality.psnr(extra.image / 255, truth, bg):.1f} dB, "
            f"{extra.pixels_blurred} px blurred, max radius {max(extra.layer_radii_px):.1f} px",
        }
    )


def case_block(opt, slices, cache, rows, figure: Path | None):
    f_numbers = (1.4, 2.8, 5.6)
    sc = make_scene("occluder")
    lens, fnum = focus_aperture_grid(np.linspace(0, 2.5, slices), f_numbers)
    key = f"occluder-block-{opt.width}x{opt.height}-{slices}"
    noisy = cached(cache, key, lambda: simulate_stack(sc, opt, lens, f_numbers=fnum, seed=7))
    clean = cached(
        cache,
        key + "-clean",
        lambda: simulate_stack(sc, opt, lens, f_numbers=fnum, seed=7, noise=False),
    )
    b, t_block, m_block = measured(
        lambda: blocks.composite_block(noisy.to_focal_stack(), compare=True)
    )
    truth = io.linear_to_srgb(np.clip(noisy.allinfocus, 0, 1))
    a_wide = optics.aperture_radius_mm(opt.focal_length_mm, f_numbers[0])
    band, near, radius = quality.edge_band(
        noisy.depth_dpt,
        blur_px_per_dpt=a_wide * opt.sensor_distance_mm(1.0) / 1000 / opt.pixel_pitch_mm,
    )
    clean_b, clean_s = b.recompose(clean.frames), b.recompose(clean.frames, focal_stack=True)
    noise_b = float(((b.result.image - clean_b) / 255)[band].std())
    noise_s = float(((b.focal_stack.image - clean_s) / 255)[band].std())
    check_b = blocks.block_halo_violations(
        b.result.final_map, b.aperture_mm, pixel_pitch_mm=opt.pixel_pitch_mm, max_radius_px=40
    )
    for name, img, noise, check in (
        (
            "block: f/1.4 focal stack only",
            b.focal_stack.image,
            noise_s,
            halo_ok(b.focal_stack.final_map, opt, f_numbers[0]),
        ),
        ("block: focus-aperture block", b.result.image, noise_b, f"{check_b.worst_ratio:.3f}"),
    ):
        rows.append(
            {
                "case": name,
                "s": t_block if "aperture" in name else float("nan"),
                "mpx_s": mpx_slices(noisy.frames, t_block) if "aperture" in name else float("nan"),
                "peak_mb": m_block if "aperture" in name else float("nan"),
                "quality": f"edge-band PSNR {quality.psnr(img / 255, truth, band):.1f} dB, bleeding "
                f"{quality.bleeding(img / 255, truth, near, band, radius):.3f}, band noise {noise:.4f}, "
                f"halo ratio {check}",
            }
        )
    if figure is not None:
        draw_figure10(noisy, b, figure)


def draw_figure10(ss, b, path: Path):
    """Sensor distance and aperture radius along a scanline across the horse's left edge."""
    fg = ss.depth_dpt > 1.5
    # the clearest edge: the longest background run on one side and foreground on the other
    best = (0, 0, 0, 1)
    for r in range(fg.shape[0]):
        line = fg[r].astype(np.int8)
        for x in np.flatnonzero(np.diff(line)) + 1:
            side = 1 if line[x] else -1  # +1: background on the left
            left = line[:x][::-1]
            right = line[x:]
            run_l = int(np.argmax(left != left[0])) or left.size
            run_r = int(np.argmax(right != right[0])) or right.size
            bg_run, fg_run = (run_l, run_r) if side > 0 else (run_r, run_l)
            score = min(bg_run / 2, fg_run)
            if score > best[0]:
                best = (score, r, int(x), side)
    _, row, edge, side = best
    half = int(max(12, min(best[0], ss.optics.width // 10)))
    if side > 0:
        x0, x1 = max(edge - 2 * half, 0), min(edge + half, ss.optics.width)
    else:
        x0, x1 = max(edge - half, 0), min(edge + 2 * half, ss.optics.width)
    xs = np.arange(x0, x1)
    s_a = b.prepared.object_sensor_mm[row, x0:x1]
    s_b = b.focal_stack.final_map[row, x0:x1]
    s_c = b.result.final_map[row, x0:x1]
    a_max = float(b.apertures_mm.max())
    a_c = b.aperture_mm[row, x0:x1]

    W, Hp, pad = 900, 260, 60
    canvas = np.full((2 * Hp + 3 * pad + 170, W, 3), 255, np.uint8)
    colours = {"a": (150, 150, 150), "b": (0, 110, 230), "c": (220, 60, 20)}  # RGB

    def plot(top, series, lo, hi, title, unit):
        cv2.rectangle(canvas, (pad, top), (W - 20, top + Hp), (0, 0, 0), 1)
        cv2.putText(
            canvas,
            title,
            (pad, top - 10),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        for v, lab in ((lo, f"{lo:.3f}"), (hi, f"{hi:.3f}")):
            y = int(top + Hp - (v - lo) / (hi - lo) * Hp)
            cv2.putText(
                canvas, lab, (2, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA
            )
        cv2.putText(
            canvas,
            unit,
            (2, top + Hp // 2),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        ex = int(pad + (edge - x0) / (x1 - 1 - x0) * (W - 20 - pad))
        cv2.line(canvas, (ex, top), (ex, top + Hp), (200, 200, 200), 1)
        for key, values, thick in series:
            pts = np.stack(
                [
                    pad + (xs - x0) / (x1 - 1 - x0) * (W - 20 - pad),
                    top + Hp - (values - lo) / (hi - lo) * Hp,
                ],
                axis=1,
            )
            cv2.polylines(
                canvas,
                [np.rint(pts).astype(np.int32).reshape(-1, 1, 2)],
                False,
                colours[key],
                thick,
                cv2.LINE_AA,
            )

    lo = float(min(s_a.min(), s_b.min(), s_c.min()))
    hi = float(max(s_a.max(), s_b.max(), s_c.max()))
    margin = 0.05 * (hi - lo or 1)
    plot(
        pad,
        [("a", s_a, 3), ("b", s_b, 2), ("c", s_c, 2)],
        lo - margin,
        hi + margin,
        f"sensor distance S along row {row} (grey line: true depth edge, x={edge})",
        "S mm",
    )
    a_lo = float(b.apertures_mm.min())
    plot(
        2 * pad + Hp,
        [("a", np.full_like(a_c, a_max), 3), ("c", a_c, 2)],
        a_lo - 0.1 * a_max,
        a_max * 1.1,
        "aperture radius A (b: same as a)",
        "A mm",
    )
    # legend and insets around the edge
    ytxt = 3 * pad + 2 * Hp - 20
    for i, (key, label) in enumerate(
        (
            ("a", "(a) all-in-focus S_hat, full aperture (halos)"),
            ("b", "(b) halo-corrected focal stack (f/1.4)"),
            ("c", "(c) focus-aperture block, two-pass"),
        )
    ):
        cv2.line(canvas, (pad + 290 * i, ytxt), (pad + 290 * i + 25, ytxt), colours[key], 3)
        cv2.putText(
            canvas,
            label,
            (pad + 290 * i + 30, ytxt + 4),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.38,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    y0, y1 = max(row - 20, 0), min(row + 20, ss.optics.height)
    plan = b.prepared.composite(mode="allfocus", halo_correction=False).image
    insets = [plan, b.focal_stack.image, b.result.image]
    top = ytxt + 20
    for i, img in enumerate(insets):
        crop = np.clip(img[y0:y1, x0:x1], 0, 255).astype(np.uint8)
        crop[min(row - y0, crop.shape[0] - 1)] = (255, 255, 0)
        scale = min(120 / crop.shape[0], 280 / crop.shape[1])
        crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        x = pad + 290 * i
        hh, ww = crop.shape[:2]
        hh, ww = min(hh, canvas.shape[0] - top), min(ww, W - x)
        canvas[top : top + hh, x : x + ww] = crop[:hh, :ww]
        cv2.putText(
            canvas,
            "abc"[i],
            (x + 3, top + 14),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    io.write_image(
        path, canvas, metadata={"kind": "figure 10 (focus-aperture block)"}, overwrite=True
    )
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--size", default="480x320", help="WxH of the simulated stacks")
    ap.add_argument("--slices", type=int, default=16, help="focus positions")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "focusd-bench-freeform"))
    ap.add_argument("--figure", default=str(REPO / "docs" / "img" / "fig10_block_scanline.png"))
    ap.add_argument("--no-figure", action="store_true")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    opt = SimOptics(28.0, 1.4, 22.3 / w, w, h, 0.0, 2.5, "sim-canon-7d-28mm")
    scale = w / 192
    cache = Path(args.cache)
    rows: list[dict] = []
    case_freeform(opt, args.slices, cache, rows, scale)
    case_beyond(opt, args.slices, cache, rows)
    case_block(opt, args.slices, cache, rows, None if args.no_figure else Path(args.figure))
    print(
        f"\nfocusd bench_freeform: {w}x{h}, {args.slices} focus positions (block: x3 apertures)\n"
    )
    print(f"| {'case':40s} | {'s':>7s} | {'Mpx*slices/s':>12s} | {'peak MB':>7s} | quality")
    print(f"|{'-' * 42}|{'-' * 9}|{'-' * 14}|{'-' * 9}|{'-' * 60}")
    for r in rows:
        print(
            f"| {r['case']:40s} | {r['s']:7.3f} | {r['mpx_s']:12.1f} | {r['peak_mb']:7.1f} | {r['quality']}"
        )


if __name__ == "__main__":
    main()
