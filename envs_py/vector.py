"""``make_vector``: n copies of a task in worker processes, observations in shared memory.

Each worker builds its own environment and writes its observation into one slot of a
memory-mapped file under /dev/shm, which the parent unlinks as soon as every worker has
mapped it, so nothing is left behind if the process dies. Only the small things (rewards,
flags, factors) travel through the pipes.

Episodes reset automatically: when copy i ends, the observation returned for it is the first
of its next episode, and ``infos[i]`` carries ``final_obs`` and ``final_factors`` of the
episode that ended, plus ``reset_factors`` of the new one.

Seeding: ``reset(seed=s)`` seeds copy i with ``s + i``, so n workers start as n single
environments seeded s, s+1, ... Every later episode k of copy i (automatic resets and fault
rebuilds alike) is reset with ``episode_seed(s + i, k)``, so an episode is a function of its
seed and its actions alone. ``restore(i, seed, episode, actions)`` uses that to put copy i
back mid-episode (a resumed run does this). A worker that dies is reported with its exit
code (``WorkerDied``), and never waited on forever.

Faults: an exception inside ``env.step`` (MuJoCo's PhysicsError, say; not ValueError or
TypeError, which mean a bad action), or a NaN or infinity in the observation or reward it
returns, ends that episode instead of the run. The worker rebuilds its environment, resets it
with a seed derived from the failed episode's, and reports the step as truncated with
``infos[i]["env_error"]`` holding the task, the worker, the last reset seed, the step of the
episode and the traceback (or what was not finite). The non-finite values themselves never
leave the worker: the step reports the last finite observation and a reward of 0.
Exceptions at construction or reset still raise ``EnvError`` in the parent.
"""

import multiprocessing as mp
import os
import tempfile
import traceback
import uuid
from collections.abc import Sequence
from multiprocessing.connection import wait
from typing import Any

import numpy as np

from .gl import python_executable


class EnvError(RuntimeError):
    """An exception inside a worker's environment, with the worker's traceback."""


class WorkerDied(RuntimeError):
    """A worker process exited while the parent was waiting for it."""


def _space_spec(space) -> dict:
    if hasattr(space, "n"):
        return {"kind": "discrete", "n": int(space.n)}
    return {
        "kind": "box",
        "shape": tuple(space.shape),
        "low": np.asarray(space.low).tolist(),
        "high": np.asarray(space.high).tolist(),
    }


def episode_seed(seed: int | None, episode: int) -> int | None:
    """The reset seed of episode ``episode`` of a copy first reset with ``seed``."""
    return None if seed is None else seed + 1_000_003 * episode


class NonFinite(ArithmeticError):
    """An env step returned a NaN or infinity: a simulator that diverged."""


def _checked_step(env, action):
    """``env.step(action)``, raising ``NonFinite`` where the observation or reward is not finite."""
    obs, reward, terminated, truncated, info = env.step(action)
    bad = []
    if not np.isfinite(reward):
        bad.append(f"reward {reward}")
    values = np.asarray(obs)
    if values.dtype.kind == "f" and not np.isfinite(values).all():
        bad.append(f"{int((~np.isfinite(values)).sum())} of {values.size} observation values")
    if bad:
        raise NonFinite(" and ".join(bad) + " not finite")
    return obs, reward, terminated, truncated, info


def _worker(index: int, name: str, kwargs: dict, conn) -> None:
    import signal

    from . import make

    # Ctrl-C and SIGTERM are the parent's to handle: it checkpoints, then closes the workers.
    # (A scheduler such as SLURM sends SIGTERM to every process of a job at once.) A worker
    # whose parent is gone sees its pipe close and exits.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)

    try:
        env = make(name, **kwargs)
        space = env.observation_space
        conn.send(
            (
                "ready",
                {
                    "obs_shape": tuple(space.shape),
                    "obs_dtype": np.dtype(space.dtype).str,
                    "action": _space_spec(env.action_space),
                    "steps_per_episode": getattr(env, "steps_per_episode", None),
                    "action_repeat": getattr(env, "action_repeat", 1),
                    "obs_names": getattr(env, "obs_names", None),
                    "action_names": getattr(env, "action_names", None),
                },
            )
        )
        _, path, shape, dtype = conn.recv()
        slots = np.memmap(path, dtype=np.dtype(dtype), mode="r+", shape=tuple(shape))
        conn.send(("ok", None))
    except ValueError as e:
        # Bad options and missing videos: the message names the problem; a traceback would bury it.
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    seed, episode, t, last_obs = None, 0, 0, None
    while True:
        try:
            cmd, arg = conn.recv()
        except (EOFError, ConnectionResetError, BrokenPipeError, KeyboardInterrupt):
            return  # the parent is gone (closed, or killed): nothing to report to
        try:
            if cmd == "reset":
                seed, episode, t = arg, 0, 0
                obs, info = env.reset(seed=arg)
                slots[index] = last_obs = obs
                conn.send(("ok", info))
            elif cmd == "restore":
                seed, episode, actions = arg
                t = len(actions)
                obs, info = env.reset(seed=episode_seed(seed, episode))
                for a in actions:
                    obs, _, terminated, truncated, info = env.step(a)
                    if terminated or truncated:
                        raise RuntimeError(
                            f"restore: the episode ended before its {len(actions)} recorded actions ran out"
                        )
                slots[index] = last_obs = obs
                conn.send(("ok", info))
            elif cmd == "step":
                t += 1
                try:
                    obs, reward, terminated, truncated, info = _checked_step(env, arg)
                except (ValueError, TypeError):
                    raise  # a bad action is the caller's bug, not an env fault
                except Exception as e:
                    what = f"{e}\n" if isinstance(e, NonFinite) else traceback.format_exc()
                    where = f"worker {index}, reset seed {seed}, episode {episode} since, step {t} of it"
                    message = f"{name} ({where}): {what}"
                    try:
                        env.close()
                    except Exception:
                        pass
                    env = make(name, **kwargs)
                    episode, t = episode + 1, 0
                    new_obs, reset_info = env.reset(seed=episode_seed(seed, episode))
                    info = {
                        "env_error": message,
                        "final_obs": np.asarray(last_obs).copy(),
                        "final_factors": None,
                        "factors": reset_info.get("factors"),
                        "reset_factors": reset_info.get("factors"),
                    }
                    slots[index] = last_obs = new_obs
                    conn.send(("ok", (0.0, False, True, info)))
                    continue
                if terminated or truncated:
                    episode, t = episode + 1, 0
                    info = dict(info, final_obs=np.asarray(obs).copy(), final_factors=info.get("factors"))
                    obs, reset_info = env.reset(seed=episode_seed(seed, episode))
                    info["reset_factors"] = reset_info.get("factors")
                    info["factors"] = reset_info.get("factors")
                slots[index] = last_obs = obs
                conn.send(("ok", (reward, terminated, truncated, info)))
            elif cmd == "close":
                env.close()
                conn.send(("ok", None))
                return
            else:
                raise ValueError(f"unknown command {cmd!r}")
        except (ConnectionResetError, BrokenPipeError):
            return  # the parent went away while we answered
        except Exception:
            conn.send(("error", traceback.format_exc()))


class VectorEnv:
    """n copies of one task in worker processes. See the module docstring.

    Why not gymnasium's ``AsyncVectorEnv``: a training run of millions of steps must outlive
    a simulator fault, and be resumed exactly. Here an exception inside ``step`` rebuilds that
    worker's env and ends only its episode (``AsyncVectorEnv`` raises, and the run is lost),
    every episode is reset with a seed derived from the copy's seed and the episode's index,
    and ``restore`` replays a copy's recorded actions to put it back mid-episode, which a
    resumed run needs. Frames travel through shared memory, as there.
    """

    def __init__(self, name: str, n: int, timeout: float = 300.0, copy: bool = True, **kwargs):
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"make_vector: n must be a positive integer, got {n!r}")
        if name != "cartpole_factors":
            from . import gl

            gl.select()  # probe once here; the workers inherit MUJOCO_GL
        self.name, self.n, self.timeout, self.copy = name, n, timeout, copy
        ctx = mp.get_context("spawn")
        ctx.set_executable(python_executable())
        self.conns, self.procs = [], []
        self._closed = False
        for i in range(n):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(i, name, kwargs, child), daemon=True, name=f"envs_py-{name}-{i}")
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
        specs = self._gather()
        spec = specs[0]
        self.single_observation_shape = spec["obs_shape"]
        self.obs_dtype = np.dtype(spec["obs_dtype"])
        self.action = spec["action"]
        self.steps_per_episode = spec["steps_per_episode"]
        self.action_repeat = spec["action_repeat"]
        self.obs_names, self.action_names = spec["obs_names"], spec["action_names"]
        shape = (n,) + tuple(spec["obs_shape"])
        path = os.path.join(
            "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir(), f"envs_py-{uuid.uuid4().hex}"
        )
        self.slots = np.memmap(path, dtype=self.obs_dtype, mode="w+", shape=shape)
        try:
            for i in range(n):
                self._send(i, ("attach", path, shape, self.obs_dtype.str))
            self._gather()
        finally:
            os.unlink(path)

    # -- plumbing ----------------------------------------------------------------------

    def _recv(self, i: int) -> Any:
        conn, proc = self.conns[i], self.procs[i]
        ready = wait([conn, proc.sentinel], timeout=self.timeout)
        if conn in ready:
            try:
                status, payload = conn.recv()
            except EOFError:
                status, payload = None, None
            if status == "error":
                raise EnvError(f"{self.name} (worker {i}): {payload.strip()}")
            if status is not None:
                return payload
        if not ready:
            raise WorkerDied(f"{self.name}: worker {i} (pid {proc.pid}) gave no answer in {self.timeout:.0f} s")
        proc.join(timeout=5)
        raise WorkerDied(f"{self.name}: worker {i} (pid {proc.pid}) died with exit code {proc.exitcode}")

    def _send(self, i: int, message) -> None:
        try:
            self.conns[i].send(message)
        except (BrokenPipeError, ConnectionResetError, EOFError):
            proc = self.procs[i]
            proc.join(timeout=5)
            raise WorkerDied(f"{self.name}: worker {i} (pid {proc.pid}) died with exit code {proc.exitcode}") from None

    def _gather(self) -> list[Any]:
        return [self._recv(i) for i in range(self.n)]

    def _obs(self) -> np.ndarray:
        return np.array(self.slots) if self.copy else self.slots

    # -- API ---------------------------------------------------------------------------

    def reset(self, seed: Any | None = None):
        """Reset every copy; ``seed`` is an int (copy i gets seed + i), a list, or None."""
        seeds: Sequence[int | None]
        if seed is None:
            seeds = [None] * self.n
        elif isinstance(seed, (list, tuple)):
            seeds = list(seed)
        else:
            seeds = [int(seed) + i for i in range(self.n)]
        for i, s in enumerate(seeds):
            self._send(i, ("reset", s))
        infos = self._gather()
        return self._obs(), infos

    def restore(self, i: int, seed: int, episode: int, actions) -> np.ndarray:
        """Put copy i back at the end of ``actions`` in its episode ``episode`` (first reset
        with ``seed``): reset with that episode's seed and replay the actions. Returns the
        frame there; later episodes continue the seed sequence."""
        self._send(i, ("restore", (int(seed), int(episode), [np.asarray(a) for a in actions])))
        self._recv(i)
        return np.array(self.slots[i])

    def step_async(self, actions) -> None:
        actions = np.asarray(actions)
        for i, a in enumerate(actions):
            self._send(i, ("step", a))

    def step_wait(self):
        results = self._gather()
        rewards = np.array([r[0] for r in results], dtype=np.float32)
        terminated = np.array([r[1] for r in results], dtype=bool)
        truncated = np.array([r[2] for r in results], dtype=bool)
        return self._obs(), rewards, terminated, truncated, [r[3] for r in results]

    def step(self, actions):
        self.step_async(actions)
        return self.step_wait()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for conn, proc in zip(self.conns, self.procs, strict=True):
            try:
                if proc.is_alive():
                    conn.send(("close", None))
                    if conn.poll(10):
                        conn.recv()
            except (OSError, EOFError, BrokenPipeError):
                pass
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
            conn.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
