"""DMControl tasks: pixels over distractor videos (``dmc/…``) and flat state vectors
(``dmc_state/…``). See docs/environments.md.

Pixel observations are ``size x size x 3`` uint8 renders of camera 0 (quadruped: camera 2).
With a video distractor, the background pixels are replaced by the current video frame:

- ``mask="segmentation"`` (default): exact, from MuJoCo's segmentation render. The skybox and
  the floor geoms (``floor``, ``ground``) are background; every other geom keeps its rendered
  colour, so the agent's pixels equal the ``distractor="none"`` render exactly.
- ``mask="color"``: Denoised MDP's rule, a pixel is background where blue dominates
  (``b > r and b > g``), for parity with published numbers.

Distractors:

- ``video``: the background video advances one frame per env step, from a random start.
- ``video_noisy_sensor``: video, and the reward of each env step is perturbed by the
  background's brightness: ``r + sensor_noise * (2 * brightness - 1)``, with the brightness
  the mean intensity of the video frame in [0, 1]. The reward now carries information that
  the agent cannot control and that has nothing to do with the task (as in Denoised MDP).
- ``video_camera_jitter``: video, and the camera position follows a smooth random walk,
  ``offset <- 0.95 * offset + jitter_scale * N(0, I)`` once per agent step.

``render_quality="fast"`` switches off MSAA, shadows and floor reflections.
"""

import importlib
import inspect
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import gl, names
from .options import Option, non_negative, positive_int, render_mode, resolve
from .videos import VideoPlayer, load_clips

DISTRACTORS = ("none", "video", "video_noisy_sensor", "video_camera_jitter")
BACKGROUND_GEOMS = ("floor", "ground")
CAMERAS = {"quadruped": 2}

PIXEL_OPTIONS = {
    "distractor": Option("none", DISTRACTORS),
    "mask": Option("segmentation", ("segmentation", "color")),
    "action_repeat": Option(2, check=positive_int()),
    "size": Option(64, check=positive_int()),
    "camera": Option(None),
    "render_quality": Option("paper", ("paper", "fast")),
    "videos": Option("default", check=(lambda v: isinstance(v, str) and v != "", "'default', 'test' or a directory")),
    "video_grayscale": Option(False, (False, True)),
    "video_split": Option("train", ("train", "eval", "all")),
    "sensor_noise": Option(1.0, check=non_negative()),
    "jitter_scale": Option(0.04, check=non_negative()),
    "return_mask": Option(False, (False, True)),
    "seed": Option(None),
    "render_mode": render_mode(),
}

STATE_OPTIONS = {
    "action_repeat": Option(1, check=positive_int()),
    # For fault-tolerance tests: a NaN observation and reward at this step of every episode
    # (0: never), as a simulator that diverged returns.
    "nan_at_step": Option(0, check=(lambda v: isinstance(v, int) and v >= 0, "an integer >= 0")),
    "seed": Option(None),
    "render_mode": render_mode(),
}


def load(domain: str, task: str, seed: int | None):
    gl.select()
    from dm_control import suite

    if (domain, task) not in suite.ALL_TASKS:
        raise ValueError(f"unknown dm_control task {domain}_{task}")
    return suite.load(domain, task, task_kwargs={"random": seed})


def time_limit(domain: str, task: str) -> float:
    """A suite task's episode length in seconds: the default of its ``time_limit`` argument."""
    module = importlib.import_module(f"dm_control.suite.{domain}")
    return inspect.signature(module.SUITE[task]).parameters["time_limit"].default


def _action_space(env) -> spaces.Box:
    spec = env.action_spec()
    return spaces.Box(spec.minimum.astype(np.float32), spec.maximum.astype(np.float32), dtype=np.float32)


class _DMCBase(gym.Env):
    """What pixel and state DMControl tasks share: seeding, action repeat, termination."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(self, name: str, domain: str, task: str, opts: dict[str, Any]):
        self.name, self.domain, self.task, self.opts = name, domain, task, opts
        self.env = load(domain, task, opts["seed"])
        self.render_mode = opts["render_mode"]
        self.action_space = _action_space(self.env)
        self.rng = np.random.default_rng(opts["seed"])
        self.action_repeat = opts["action_repeat"]
        steps = round(time_limit(domain, task) / self.env.control_timestep())
        self.steps_per_episode = steps // opts["action_repeat"]
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.env.control_timestep())}

    def _seed(self, seed: int | None) -> None:
        super().reset(seed=seed)
        if seed is not None:
            self.env.task.random.seed(seed)
            self.rng = np.random.default_rng(seed)

    def _factors(self) -> dict[str, np.ndarray]:
        p = self.env.physics
        return {"agent": np.concatenate([p.data.qpos, p.data.qvel]).astype(np.float32)}

    def _repeat(self, action, per_env_step) -> tuple:
        action = np.asarray(action, dtype=np.float64)
        reward, ts = 0.0, None
        for _ in range(self.opts["action_repeat"]):
            ts = self.env.step(action)
            reward += (ts.reward or 0.0) + per_env_step()
            if ts.last():
                break
        terminated = bool(ts.last() and ts.discount == 0.0)
        truncated = bool(ts.last() and not terminated)
        return ts, reward, terminated, truncated


class DMCPixels(_DMCBase):
    """``dmc/<domain>_<task>``: 64x64 frames over distractor videos."""

    def __init__(self, name: str, domain: str, task: str, **kwargs):
        opts = resolve(name, PIXEL_OPTIONS, kwargs)
        super().__init__(name, domain, task, opts)
        self.size = opts["size"]
        self.camera = opts["camera"] if opts["camera"] is not None else CAMERAS.get(domain, 0)
        model = self.env.physics.model
        if opts["render_quality"] == "fast":
            model.vis.quality.offsamples = 0
            model.light_castshadow[:] = 0
            model.mat_reflectance[:] = 0
        self.uses_video = opts["distractor"] != "none"
        self.player = None
        if self.uses_video:
            self.player = VideoPlayer(
                load_clips(opts["videos"], self.size, opts["video_grayscale"], opts["video_split"])
            )
        names = [model.geom(i).name for i in range(model.ngeom)]
        self.background_geoms = np.array([i for i, n in enumerate(names) if n in BACKGROUND_GEOMS], dtype=np.int64)
        # Fixed cameras read cam_pos, tracking ones cam_pos0 and cam_poscom0: offset all three.
        self.cam_fields = ("cam_pos", "cam_pos0", "cam_poscom0")
        self.cam_base = [getattr(model, f)[self.camera].copy() for f in self.cam_fields]
        self.cam_offset = np.zeros(3)
        self.observation_space = spaces.Box(0, 255, (self.size, self.size, 3), dtype=np.uint8)
        self.last_obs = None
        self.last_mask = None

    # -- the pieces of one frame -------------------------------------------------------

    def _background_mask(self, rgb: np.ndarray) -> np.ndarray:
        if self.opts["mask"] == "color":
            r, g, b = (rgb[..., i].astype(np.int16) for i in range(3))
            return (b > r) & (b > g)
        seg = self.env.physics.render(self.size, self.size, camera_id=self.camera, segmentation=True)
        objid, objtype = seg[..., 0], seg[..., 1]
        import mujoco

        return (objtype == -1) | ((objtype == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(objid, self.background_geoms))

    def _frame(self) -> np.ndarray:
        rgb = self.env.physics.render(self.size, self.size, camera_id=self.camera)
        if not self.uses_video:
            self.last_mask = np.zeros(rgb.shape[:2], dtype=bool)
            return rgb
        mask = self._background_mask(rgb)
        self.last_mask = mask
        return np.where(mask[..., None], self.player.current(), rgb)

    def _brightness(self) -> float:
        return float(self.player.current().mean()) / 255.0

    def _sensor_noise(self) -> float:
        if self.opts["distractor"] != "video_noisy_sensor":
            return 0.0
        return self.opts["sensor_noise"] * (2.0 * self._brightness() - 1.0)

    def _per_env_step(self) -> float:
        """Called once per env step, after physics: advances the video, returns the reward noise."""
        if self.player is None:
            return 0.0
        self.player.advance()
        return self._sensor_noise()

    def _move_camera(self, reset: bool) -> None:
        if self.opts["distractor"] != "video_camera_jitter":
            return
        if reset:
            self.cam_offset = np.zeros(3)
        else:
            self.cam_offset = 0.95 * self.cam_offset + self.opts["jitter_scale"] * self.rng.standard_normal(3)
        model = self.env.physics.model
        for field, base in zip(self.cam_fields, self.cam_base, strict=True):
            getattr(model, field)[self.camera] = base + self.cam_offset
        self.env.physics.forward()

    def _info(self) -> dict[str, Any]:
        factors = self._factors()
        if self.player is not None:
            small = self.player.current()[:: self.size // 4, :: self.size // 4].mean(axis=-1) / 255.0
            factors["background"] = np.concatenate(
                [[self.player.position(), self._brightness()], small.ravel()]
            ).astype(np.float32)
        if self.opts["distractor"] == "video_camera_jitter":
            factors["camera"] = self.cam_offset.astype(np.float32)
        info = {"factors": factors}
        if self.opts["return_mask"]:
            info["mask"] = self.last_mask
        return info

    # -- gymnasium API -----------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None):
        self._seed(seed)
        self.env.reset()
        if self.player is not None:
            self.player.reset(self.rng)
        self._move_camera(reset=True)
        self.last_obs = self._frame()
        return self.last_obs, self._info()

    def step(self, action):
        _, reward, terminated, truncated = self._repeat(action, self._per_env_step)
        self._move_camera(reset=False)
        self.last_obs = self._frame()
        return self.last_obs, float(reward), terminated, truncated, self._info()

    def render(self):
        return self.last_obs if self.render_mode == "rgb_array" else None

    def close(self):
        self.env.close()


class DMCState(_DMCBase):
    """``dmc_state/<domain>_<task>``: the task's observation dict, flattened to float32."""

    def __init__(self, name: str, domain: str, task: str, **kwargs):
        super().__init__(name, domain, task, resolve(name, STATE_OPTIONS, kwargs))
        dim = sum(int(np.prod(s.shape)) for s in self.env.observation_spec().values())
        self.observation_space = spaces.Box(-np.inf, np.inf, (dim,), dtype=np.float32)
        model = self.env.physics.model.ptr
        self.obs_names = names.dmc_obs_names(model, self.env.observation_spec())
        self.action_names = names.actuator_names(model, self.action_space.shape[0])

    @staticmethod
    def _flat(ts) -> np.ndarray:
        return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in ts.observation.values()])

    def reset(self, seed: int | None = None, options: dict | None = None):
        self._seed(seed)
        self.t = 0
        return self._flat(self.env.reset()), {"factors": self._factors()}

    def step(self, action):
        ts, reward, terminated, truncated = self._repeat(action, lambda: 0.0)
        obs, self.t = self._flat(ts), self.t + 1
        if self.t == self.opts["nan_at_step"]:
            obs, reward = np.full_like(obs, np.nan), float("nan")
        return obs, float(reward), terminated, truncated, {"factors": self._factors()}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.env.physics.render(64, 64, camera_id=CAMERAS.get(self.domain, 0))

    def close(self):
        self.env.close()
