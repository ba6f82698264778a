"""A probe of larger, noisier renders: the independent scenes upsampled with fresh white noise.

Not a render: each frame of ``../shared/data/independent/NAME`` is upsampled ``--factor`` times
(cubic) and white Gaussian noise is added at ``--noise`` times the stack's own level (the
robust sigma of neighbouring slices' Laplacian differences); the truth is upsampled alike.
The texture then holds no detail finer than the small render's, so the focus signal is weak
against the noise: a hard case for depth from focus. Prints focusd (halo on and off) against
the naive argmax floor, overall / band PSNR in dB (``focusd.daemon.bench.score_scene``)::

    .venv/bin/python benchmarks/probe_upsampled.py --factor 3 --noise 3
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from focusd.daemon import bench
from focusd.pipeline.stack import FocalStack

ROOT = Path(__file__).resolve().parent.parent
INDEPENDENT = ROOT.parent / "shared" / "data" / "independent"


def stack_noise(frames: np.ndarray) -> float:
    """Noise sigma (fraction of full scale) from neighbouring slices' Laplacian differences."""
    unit = float(np.iinfo(frames.dtype).max)
    d = (frames[1:].astype(np.float32) - frames[:-1].astype(np.float32)) / unit
    lap = (4 * d[:, 1:-1, 1:-1] - d[:, :-2, 1:-1] - d[:, 2:, 1:-1] - d[:, 1:-1, :-2]
           - d[:, 1:-1, 2:])
    return float(np.median(np.abs(lap)) / 0.6745 / np.sqrt(20) / np.sqrt(2))


def probe(name: str, factor: float, noise: float, seed: int = 0) -> bench.RecordedScene:
    scene = bench.load_recorded_scene(INDEPENDENT / name)
    st = scene.stack
    unit = float(np.iinfo(st.frames.dtype).max)
    sigma = noise * stack_noise(st.frames)
    rng = np.random.default_rng(seed)

    def up(image):
        return cv2.resize(image, None, fx=factor, fy=factor, interpolation=cv2.INTER_CUBIC)

    frames = []
    for frame in st.frames:
        light = up(frame.astype(np.float32) / unit)
        light += rng.normal(0.0, sigma, light.shape).astype(np.float32)
        frames.append(np.clip(np.rint(light * unit), 0, unit).astype(st.frames.dtype))
    frames = np.stack(frames)
    h, w = frames.shape[1:3]
    pitch = st.camera.pixel_pitch_mm
    camera = dataclasses.replace(st.camera, width=w, height=h,
                                 pixel_pitch_mm=None if pitch is None else pitch / factor)
    truths = {k: (np.clip(up(t.astype(np.float32)), 0, 1),
                  cv2.resize(b.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0)
              for k, (t, b) in scene.truths.items()}
    return bench.RecordedScene(f"{name}@{factor:g}x", FocalStack(frames, st.info, camera,
                                                                color=st.color), truths)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factor", type=float, default=3.0)
    ap.add_argument("--noise", type=float, default=1.0, help="times the stack's own noise")
    ap.add_argument("scenes", nargs="*", default=["dslr-small", "phone-small",
                                                  "highlights-small"])
    args = ap.parse_args()
    for name in args.scenes:
        rows = {r["method"]: r for r in bench.score_scene(probe(name, args.factor, args.noise),
                                                          peers=False)}
        print(f"{name} x{args.factor:g}, noise x{args.noise:g}: " + " | ".join(
            f"{k} {r['psnr_db']:.2f} / {r['psnr_band_db']:.2f}" for k, r in rows.items()),
            flush=True)


if __name__ == "__main__":
    main()
