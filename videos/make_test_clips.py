"""Generate the small clip set committed in videos/test_clips/ (used by the tests).

Each clip is 48 frames of 64x64 colour with moving shapes over a drifting gradient, written as
mp4 (mp4v) with OpenCV, so the tests exercise the same decoding path as real footage.
Run from the repo root: .venv/bin/python videos/make_test_clips.py
"""

import os

import cv2
import numpy as np

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "test_clips")


def clip(seed: int, frames: int = 48, size: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    colors = rng.integers(40, 255, size=(3, 3))
    out = []
    for t in range(frames):
        phase = t / frames * 2 * np.pi
        base = 0.5 + 0.5 * np.sin(6 * xx + 4 * yy + phase + seed)
        img = (base[..., None] * colors[0] * 0.6).astype(np.uint8)
        for k in range(2):
            cx = int(size * (0.5 + 0.35 * np.cos(phase * (k + 1) + seed)))
            cy = int(size * (0.5 + 0.35 * np.sin(phase * (k + 1) + 2 * seed)))
            cv2.circle(img, (cx, cy), 6 + 3 * k, tuple(int(c) for c in colors[k + 1]), -1)
        out.append(img)
    return np.stack(out)


def main() -> None:
    os.makedirs(OUT, exist_ok=True)
    for seed in range(4):
        path = os.path.join(OUT, f"clip{seed}.mp4")
        frames = clip(seed)
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), 25, (64, 64))
        for f in frames:
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        writer.release()
        print(path, os.path.getsize(path))


if __name__ == "__main__":
    main()
