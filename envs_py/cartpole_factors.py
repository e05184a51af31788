"""``cartpole_factors``: CartPole with one distractor per latent category.

Discrete actions {0: push left, 1: push right}, the classic CartPole dynamics (Barto, Sutton
and Anderson 1983, with gymnasium's constants), drawn to 64x64 RGB by our own code: no GL.
Carts and poles are drawn at whole pixels, or with ``shading="cover"`` shaded by the share of
each pixel they cover.

What the frame shows, one thing per latent block:

- ``ar`` (controllable, reward-relevant): the main cartpole, in rows 0-35. The episode
  terminates when its pole passes 12 degrees or the cart leaves [-2.4, 2.4], or is truncated
  after 500 steps.
- ``an`` (controllable, reward-irrelevant): a light in the top-right corner whose colour is
  the last action (red for left, green for right).
- ``nr`` (uncontrollable, reward-relevant): a gauge bar along the bottom, driven by a
  clipped Gaussian random walk g in [0, 1].
- ``nn`` (uncontrollable, reward-irrelevant): a second, smaller cartpole in rows 37-59,
  driven by random actions (reset whenever it falls), optionally over a video background.
  With ``distractor_pushes="shown"`` a light at the left of its band shows its last push.

Reward: ``1 + 0.5 * g`` on every step after which the main pole still stands, 0 on the step
on which it falls. ``info["factors"]`` holds ``cartpole`` (x, x_dot, theta, theta_dot),
``light`` (the last action), ``gauge`` (g), ``distractor`` (the second cartpole's four
variables) and, with a video, ``background`` (playback position).

With ``action_repeat`` k, one agent step holds the action for k physics steps and returns the
sum of their rewards; ``max_steps`` still counts physics steps.
"""

from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .options import Option, non_negative, positive_int, render_mode, resolve
from .videos import VideoPlayer, load_clips

SIZE = 64
GRAVITY, CART_MASS, POLE_MASS, HALF_LENGTH, FORCE, TAU = 9.8, 1.0, 0.1, 0.5, 10.0, 0.02
THETA_LIMIT, X_LIMIT = 12 * 2 * np.pi / 360, 2.4
# Drawn pole length per unit of pole length and pixel scale: 2.4 makes the main pole 29 px,
# so the 12-degree tilt that ends an episode moves its tip 6 px; the distractor's (1.6)
# fits its shorter band.
MAIN_POLE, DISTRACTOR_POLE = 2.4, 1.6

OPTIONS = {
    "background": Option("none", ("none", "video")),
    "videos": Option("default"),
    "video_split": Option("train", ("train", "eval", "all")),
    "gauge_step": Option(0.05, check=non_negative()),
    "max_steps": Option(500, check=positive_int()),
    # Physics steps per agent step; rewards add up over them, and max_steps counts physics steps.
    "action_repeat": Option(1, check=positive_int()),
    # How carts and poles are drawn: at whole pixels, or shaded by the share of each pixel
    # they cover, which shows sub-pixel motion (docs/environments.md).
    "shading": Option("pixel", ("pixel", "cover")),
    # Whether the frame shows the second cartpole's last random push, as a light of its own
    # at the left of its band (docs/environments.md). Hidden by default: then its velocities
    # show only in its sub-pixel motion, where the main cartpole's follow the agent's actions.
    "distractor_pushes": Option("hidden", ("hidden", "shown")),
    # For fault-tolerance tests: raise RuntimeError at this step of every episode (0: never).
    "fault_at_step": Option(0, check=(lambda v: isinstance(v, int) and v >= 0, "an integer >= 0")),
    # And: a NaN reward at this step of every episode (0: never), as a diverged simulator gives.
    "nan_at_step": Option(0, check=(lambda v: isinstance(v, int) and v >= 0, "an integer >= 0")),
    "seed": Option(None),
    "render_mode": render_mode(),
}

LIGHT_COLOURS = np.array([[230, 40, 40], [40, 230, 40]], dtype=np.uint8)
# The second cartpole's push light (`distractor_pushes="shown"`): where it is drawn, and its
# colours, orange for left and cyan for right.
PUSH_LIGHT = (slice(39, 44), slice(1, 6))
PUSH_COLOURS = np.array([[250, 150, 30], [30, 200, 230]], dtype=np.uint8)


class _Cartpole:
    """The classic cart-pole: Euler integration of the equations of gymnasium's CartPole-v1."""

    def __init__(self):
        self.state = np.zeros(4)

    def reset(self, rng: np.random.Generator) -> None:
        self.state = rng.uniform(-0.05, 0.05, size=4)

    def step(self, action: int) -> None:
        x, x_dot, theta, theta_dot = self.state
        force = FORCE if action == 1 else -FORCE
        cos, sin = np.cos(theta), np.sin(theta)
        total = CART_MASS + POLE_MASS
        temp = (force + POLE_MASS * HALF_LENGTH * theta_dot**2 * sin) / total
        theta_acc = (GRAVITY * sin - cos * temp) / (HALF_LENGTH * (4.0 / 3.0 - POLE_MASS * cos**2 / total))
        x_acc = temp - POLE_MASS * HALF_LENGTH * theta_acc * cos / total
        self.state = np.array(
            [x + TAU * x_dot, x_dot + TAU * x_acc, theta + TAU * theta_dot, theta_dot + TAU * theta_acc]
        )

    def fallen(self) -> bool:
        x, _, theta, _ = self.state
        return bool(abs(x) > X_LIMIT or abs(theta) > THETA_LIMIT)


# With `shading="cover"` the cart's cover of each pixel is exact and the pole's is sampled on a
# SUPERSAMPLE x SUPERSAMPLE grid, so a shape drawn a fraction of a pixel further along changes
# the pixels at its edges. Drawn at whole pixels (the default), the second cart (9 px per
# unit) moves in the frame in steps of 0.11 units.
SUPERSAMPLE = 8


def _cover(rows: np.ndarray, cols: np.ndarray, inside) -> np.ndarray:
    """The fraction of each pixel of `rows` x `cols` inside the shape `inside(row, col)`,
    which takes continuous coordinates (pixel (r, c) spans [r, r + 1) x [c, c + 1))."""
    sub = (np.arange(SUPERSAMPLE) + 0.5) / SUPERSAMPLE
    r = (rows[:, None] + sub).reshape(-1, 1)
    c = (cols[:, None] + sub).reshape(1, -1)
    return inside(r, c).reshape(len(rows), SUPERSAMPLE, len(cols), SUPERSAMPLE).mean(axis=(1, 3))


class _Geometry(NamedTuple):
    """Where a cartpole is drawn in its band of rows [top, top + height): both shadings draw
    the same shapes, one at whole pixels and one by covered area."""

    offset: float  # the cart's centre, in columns from the frame's centre
    rail: int  # the rail's row; the cart sits on it
    cart_w: int
    cart_h: int
    theta: float
    length: float  # the pole's drawn length in pixels

    @staticmethod
    def of(state: np.ndarray, top: int, height: int, scale: float, drawn: float) -> "_Geometry":
        x, _, theta, _ = state
        cart_w, cart_h = max(3, int(scale * 0.5)), max(2, int(scale * 0.3))
        return _Geometry(x * scale, top + height - 3, cart_w, cart_h, theta, 2 * HALF_LENGTH * scale * drawn)


RAIL_COLOUR = (110, 110, 110)


def _draw_cartpole_cover(
    img: np.ndarray, state: np.ndarray, top: int, height: int, scale: float, drawn: float, colour, pole_colour
) -> None:
    """Cart as a box on a rail, pole as a 3-pixel-wide segment, each blended over what is
    there by the share of the pixel it covers (`shading="cover"`)."""
    g = _Geometry.of(state, top, height, scale, drawn)
    centre = SIZE / 2 + 0.5 + g.offset
    img[g.rail, :] = RAIL_COLOUR
    half_w = g.cart_w // 2 + 0.5
    base = np.array([g.rail - g.cart_h + 0.5, centre])
    pole = np.array([-np.cos(g.theta), np.sin(g.theta)]) * g.length

    def stick(r, c):
        dr, dc = r - base[0], c - base[1]
        t = np.clip((dr * pole[0] + dc * pole[1]) / (pole @ pole), 0.0, 1.0)
        return (dr - t * pole[0]) ** 2 + (dc - t * pole[1]) ** 2 <= 1.5**2

    rows, cols = np.arange(top, top + height), np.arange(SIZE)
    in_rows = ((rows >= g.rail - g.cart_h) & (rows < g.rail))[:, None]
    cart = in_rows * np.clip(np.minimum(cols + 1, centre + half_w) - np.maximum(cols, centre - half_w), 0.0, 1.0)
    band = img[top : top + height].astype(np.float32)
    # The pole's cover, sampled only in the columns its segment (3 px wide) can reach.
    reach = int(np.floor(min(base[1], base[1] + pole[1]) - 2)), int(np.ceil(max(base[1], base[1] + pole[1]) + 2))
    near = np.arange(max(reach[0], 0), min(reach[1], SIZE))
    stick_cover = np.zeros((height, SIZE))
    stick_cover[:, near] = _cover(rows, near, stick)
    for cover, col in ((cart, colour), (stick_cover, pole_colour)):
        cover = cover[..., None]
        band = band * (1.0 - cover) + np.asarray(col, np.float32) * cover
    img[top : top + height] = np.round(band).astype(np.uint8)


def _draw_cartpole_pixels(
    img: np.ndarray, state: np.ndarray, top: int, height: int, scale: float, drawn: float, colour, pole_colour
) -> None:
    """Cart as a box on a rail, pole as a 3-pixel line, at whole pixels (`shading="pixel"`)."""
    g = _Geometry.of(state, top, height, scale, drawn)
    cx = round(SIZE / 2 + g.offset)
    img[g.rail, :] = RAIL_COLOUR
    left, right = max(cx - g.cart_w // 2, 0), max(min(cx + g.cart_w // 2 + 1, SIZE), 0)
    img[max(g.rail - g.cart_h, 0) : g.rail, left:right] = colour
    for s in np.linspace(0.0, 1.0, 2 * int(g.length) + 1):
        px = round(cx + s * g.length * np.sin(g.theta))
        py = round(g.rail - g.cart_h - s * g.length * np.cos(g.theta))
        if top <= py < top + height:
            img[py, max(px - 1, 0) : max(min(px + 2, SIZE), 0)] = pole_colour


DRAW = {"pixel": _draw_cartpole_pixels, "cover": _draw_cartpole_cover}


class CartpoleFactors(gym.Env):
    """The environment; see the module docstring."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, name: str = "cartpole_factors", **kwargs):
        self.name = name
        self.opts = resolve(name, OPTIONS, kwargs)
        self.render_mode = self.opts["render_mode"]
        self.action_space = spaces.Discrete(2)
        self.observation_space = spaces.Box(0, 255, (SIZE, SIZE, 3), dtype=np.uint8)
        self.action_repeat = self.opts["action_repeat"]
        self.steps_per_episode = -(-self.opts["max_steps"] // self.action_repeat)
        self.rng = np.random.default_rng(self.opts["seed"])
        self.main, self.other = _Cartpole(), _Cartpole()
        self.player = None
        if self.opts["background"] == "video":
            self.player = VideoPlayer(load_clips(self.opts["videos"], SIZE, False, self.opts["video_split"]))
        self.gauge, self.light, self.push, self.t = 0.5, 0, 0, 0
        self.last_obs = None

    def _draw(self) -> np.ndarray:
        img = np.zeros((SIZE, SIZE, 3), dtype=np.uint8)
        if self.player is not None:
            img[:] = self.player.current() // 2
        draw = DRAW[self.opts["shading"]]
        draw(img, self.main.state, 0, 36, 12.0, MAIN_POLE, (80, 140, 255), (235, 200, 60))
        draw(img, self.other.state, 37, 23, 9.0, DISTRACTOR_POLE, (200, 90, 220), (240, 140, 250))
        img[1:7, SIZE - 7 : SIZE - 1] = LIGHT_COLOURS[self.light]
        if self.opts["distractor_pushes"] == "shown":
            img[PUSH_LIGHT] = PUSH_COLOURS[self.push]
        img[SIZE - 4 : SIZE - 1, 1 : SIZE - 1] = (40, 40, 40)
        img[SIZE - 4 : SIZE - 1, 1 : 1 + round(self.gauge * (SIZE - 2))] = (250, 250, 250)
        return img

    def _info(self) -> dict[str, Any]:
        factors = {
            "cartpole": self.main.state.astype(np.float32),
            "light": np.array([self.light], dtype=np.float32),
            "gauge": np.array([self.gauge], dtype=np.float32),
            "distractor": self.other.state.astype(np.float32),
        }
        if self.player is not None:
            factors["background"] = np.array([self.player.position()], dtype=np.float32)
        return {"factors": factors}

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.main.reset(self.rng)
        self.other.reset(self.rng)
        self.gauge, self.light, self.push, self.t = float(self.rng.uniform(0.2, 0.8)), 0, 0, 0
        if self.player is not None:
            self.player.reset(self.rng)
        self.last_obs = self._draw()
        return self.last_obs, self._info()

    def step(self, action):
        action = int(np.asarray(action).reshape(-1)[0])
        if self.opts["fault_at_step"] and self.t + 1 == self.opts["fault_at_step"]:
            raise RuntimeError(f"{self.name}: injected fault at step {self.t + 1}")
        if action not in (0, 1):
            raise ValueError(f"{self.name}: action must be 0 or 1, got {action}")
        diverges = self.t + 1 == self.opts["nan_at_step"]
        reward, terminated, truncated = 0.0, False, False
        for _ in range(self.action_repeat):
            self.main.step(action)
            self.push = int(self.rng.integers(2))
            self.other.step(self.push)
            if self.other.fallen():
                self.other.reset(self.rng)
            self.gauge = float(np.clip(self.gauge + self.opts["gauge_step"] * self.rng.standard_normal(), 0.0, 1.0))
            self.t += 1
            if self.player is not None:
                self.player.advance()
            terminated = self.main.fallen()
            truncated = not terminated and self.t >= self.opts["max_steps"]
            reward += 0.0 if terminated else 1.0 + 0.5 * self.gauge
            if terminated or truncated:
                break
        self.light = action
        self.last_obs = self._draw()
        return self.last_obs, float("nan") if diverges else reward, terminated, truncated, self._info()

    def render(self):
        return self.last_obs if self.render_mode == "rgb_array" else None

    def close(self):
        pass
