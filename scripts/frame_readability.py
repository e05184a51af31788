"""How much of each cartpole the frames themselves show, as a reference for `cip probe`.

Ridge regression the way `cip probe` did it until session 15 (standardised features; the
penalty picked on the last fifth of the training rows; R^2 on the last 30%, held out; the
probe now scales its penalty by the mean feature variance and picks it by 5-fold
cross-validation over episodes), but from raw pixels
instead of a latent block: the grayscale rows of the group's band (main cartpole rows 0-35,
second cartpole rows 37-59) in the last 3 frames, to the group's four factors, on
random-action episodes of `cartpole_factors`.
It bounds nothing, since a nonlinear read or a longer history can do better, but a latent
block whose R^2 falls far below this has not kept what a linear read of 3 frames sees.

    .venv/bin/python scripts/frame_readability.py [env steps, default 8000]
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs_py  # noqa: E402

BANDS = {"cartpole": slice(0, 36), "distractor": slice(37, 60)}
HISTORY = 3


def collect(steps: int):
    env = envs_py.make("cartpole_factors", seed=0)
    rng = np.random.default_rng(0)
    x = {g: [] for g in BANDS}
    y = {g: [] for g in BANDS}
    obs, _ = env.reset()
    frames = [obs.mean(-1) / 255.0] * HISTORY
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(int(rng.integers(2)))
        frames = frames[1:] + [obs.mean(-1) / 255.0]
        for g, band in BANDS.items():
            x[g].append(np.concatenate([f[band].ravel() for f in frames]))
            y[g].append(info["factors"][g])
        if terminated or truncated:
            obs, _ = env.reset()
            frames = [obs.mean(-1) / 255.0] * HISTORY
    return {g: (np.array(x[g]), np.array(y[g])) for g in BANDS}


def held_out_r2(x: np.ndarray, y: np.ndarray):
    """Per-dimension R^2 on the last 30% of the rows."""
    train, test = int(0.7 * len(x)), slice(int(0.7 * len(x)), None)
    fit, pick = slice(0, int(0.8 * train)), slice(int(0.8 * train), train)
    x = (x - x[:train].mean(0)) / (x[:train].std(0) + 1e-6)

    def ridge(penalty):
        y_mean = y[fit].mean(0)
        w = np.linalg.solve(x[fit].T @ x[fit] + penalty * np.eye(x.shape[1]), x[fit].T @ (y[fit] - y_mean))
        return lambda rows: x[rows] @ w + y_mean

    def r2(predict, rows):
        return 1 - ((y[rows] - predict(rows)) ** 2).sum(0) / ((y[rows] - y[rows].mean(0)) ** 2).sum(0)

    best = max((ridge(p) for p in (1.0, 10.0, 100.0, 1000.0)), key=lambda f: r2(f, pick).mean())
    return r2(best, test)


if __name__ == "__main__":
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 8000
    for group, (x, y) in collect(steps).items():
        r2 = held_out_r2(x, y)
        print(f"{group}: R^2 from {HISTORY} frames' pixels, (x, x_dot, theta, theta_dot) = {np.round(r2, 2)}, mean {r2.mean():.2f}")
