"""Behaviour of the envs_py tasks: spaces, seeding, distractors, cartpole_factors, vectors."""

import numpy as np
import pytest

import envs_py
from envs_py.cartpole_factors import (
    LIGHT_COLOURS,
    PUSH_COLOURS,
    PUSH_LIGHT,
    _Cartpole,
    _draw_cartpole_cover,
    _draw_cartpole_pixels,
)
from envs_py.videos import VideoError

STATE_TASKS = [
    "dmc_state/cartpole_swingup",
    "gym/Hopper-v5",
    "metaworld/reach",
    "metaworld_sparse/reach",
    "adroit/door",
]


def rollout(env, seed, steps, actions=None):
    obs, info = env.reset(seed=seed)
    out = [(obs.copy(), 0.0, info)]
    rng = np.random.default_rng(seed)
    for t in range(steps):
        if actions is not None:
            a = actions[t]
        elif hasattr(env.action_space, "n"):
            a = int(rng.integers(env.action_space.n))
        else:
            a = rng.uniform(-1, 1, env.action_space.shape)
        obs, r, _term, _trunc, info = env.step(a)
        out.append((obs.copy(), r, info))
    return out


@pytest.mark.parametrize("name", ["cartpole_factors", "dmc/cheetah_run", *STATE_TASKS])
def test_every_family_passes_gymnasiums_env_checker(name):
    """gymnasium's own checker: spaces, reset(seed, options), seeding, step, render."""
    import warnings

    import gymnasium
    from gymnasium.utils.env_checker import check_env

    env = envs_py.make(name, seed=0)
    assert isinstance(env, gymnasium.Env) and "rgb_array" in env.metadata["render_modes"]
    assert env.render_mode == "rgb_array"
    with warnings.catch_warnings():
        # Unbounded state boxes, and no registry spec to try other render modes with.
        warnings.simplefilter("ignore", UserWarning)
        check_env(env)
    obs, _ = env.reset(seed=5, options={})
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    if obs.dtype == np.uint8:
        assert np.array_equal(frame, obs), "a pixel task renders the frame it observes"
    env.close()
    assert envs_py.make(name, seed=0, render_mode=None).render() is None


@pytest.mark.parametrize("name", ["metaworld/reach", "adroit/door"])
def test_an_episode_is_a_function_of_its_seed_alone(name):
    """A reset with a seed gives the episode a fresh env with that seed gives, whatever ran
    before (Meta-World's task wrapper drew its task before the reset seeded it), and another
    seed another episode (the task or the door's place)."""
    used, fresh = envs_py.make(name, seed=0), envs_py.make(name, seed=0)
    rollout(used, 1, 5)
    a, b, c = rollout(used, 7, 3), rollout(fresh, 7, 3), rollout(fresh, 8, 3)
    assert all(np.array_equal(x[0], y[0]) and x[1] == y[1] for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0][0], c[0][0])


def test_adroit_door_has_the_original_dense_reward_and_reports_success():
    """Rajeswaran et al. (2017): -0.1 |palm - handle| - 0.1 (hinge - 1.57)^2 - 1e-5 |qvel|^2,
    plus 2, 8 and 10 past hinge angles 0.2, 1.0 and 1.35; success is the hinge past 1.35."""
    env = envs_py.make("adroit/door")
    assert env.observation_space.shape == (39,) and env.action_space.shape == (28,)
    assert env.steps_per_episode == 200
    door = env.env.unwrapped
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        _, r, _, _, info = env.step(rng.uniform(-1, 1, 28))
        d = door.data
        hinge = float(d.qpos[door.door_hinge_addrs])
        want = -0.1 * np.linalg.norm(d.site_xpos[door.grasp_site_id] - d.site_xpos[door.handle_site_id])
        want += -0.1 * (hinge - 1.57) ** 2 - 1e-5 * np.sum(d.qvel**2)
        want += 2 * (hinge > 0.2) + 8 * (hinge > 1.0) + 10 * (hinge > 1.35)
        assert r == pytest.approx(want, abs=1e-9)
        assert bool(info["success"]) == (hinge >= 1.35)
    # An opened door: the bonuses and success.
    qpos = d.qpos.copy()
    qpos[door.door_hinge_addrs] = 1.4
    door.set_state(qpos, np.zeros_like(d.qvel))
    _, r, _, _, info = env.step(np.zeros(28))
    assert bool(info["success"]) and r > 19
    env.close()


@pytest.mark.parametrize("name", ["dmc/cheetah_run", "cartpole_factors"])
def test_pixel_tasks_reset_and_step(name):
    env = envs_py.make(name, seed=0)
    obs, info = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    assert env.observation_space.shape == (64, 64, 3)
    action = 1 if hasattr(env.action_space, "n") else np.zeros(env.action_space.shape)
    obs, r, term, trunc, info = env.step(action)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    assert isinstance(r, float) and isinstance(term, bool) and isinstance(trunc, bool)
    assert all(v.dtype == np.float32 and v.ndim == 1 for v in info["factors"].values())


@pytest.mark.parametrize("name", STATE_TASKS)
def test_state_tasks_reset_and_step(name):
    env = envs_py.make(name, seed=0)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape and obs.ndim == 1
    obs2, r, _term, _trunc, info = env.step(np.zeros(env.action_space.shape, np.float32))
    assert obs2.dtype == np.float32 and obs2.shape == obs.shape
    assert np.isfinite(r) and info["factors"]["agent"].dtype == np.float32
    if name.startswith("metaworld_sparse"):
        assert r in (0.0, 1.0)


def test_state_tasks_name_their_dimensions_by_joint_and_actuator():
    cheetah = envs_py.make("dmc_state/cheetah_run")
    # dm_control's cheetah: position is qpos without rootx, velocity all of qvel.
    assert cheetah.obs_names[:3] == ["pos:rootz", "pos:rooty", "pos:bthigh"]
    assert cheetah.obs_names[8] == "vel:rootx" and len(cheetah.obs_names) == 17
    assert cheetah.action_names == ["bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"]
    half = envs_py.make("gym/HalfCheetah-v5")
    assert len(half.obs_names) == 17 and half.obs_names[0] == "pos:rootz" and half.obs_names[8] == "vel:rootx"
    assert half.action_names == ["bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"]
    door = envs_py.make("adroit/door")
    assert door.obs_names is None and len(door.action_names) == 28
    vec = envs_py.make_vector("dmc_state/cheetah_run", 1)
    try:
        assert vec.obs_names == cheetah.obs_names and vec.action_names == cheetah.action_names
    finally:
        vec.close()


@pytest.mark.parametrize(
    "name,kwargs", [("dmc/walker_walk", {"distractor": "video"}), ("cartpole_factors", {"background": "video"})]
)
def test_same_seed_same_frames(name, kwargs):
    a = rollout(envs_py.make(name, **kwargs), seed=7, steps=4)
    b = rollout(envs_py.make(name, **kwargs), seed=7, steps=4)
    c = rollout(envs_py.make(name, **kwargs), seed=8, steps=4)
    assert all(np.array_equal(x[0], y[0]) and x[1] == y[1] for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x[0], y[0]) for x, y in zip(a, c, strict=True))


def test_video_segmentation_keeps_agent_pixels_and_moves_background():
    kw = {"seed": 3, "render_quality": "fast"}
    video = envs_py.make("dmc/cheetah_run", distractor="video", return_mask=True, videos="test", **kw)
    plain = envs_py.make("dmc/cheetah_run", distractor="none", **kw)
    acts = np.random.default_rng(0).uniform(-1, 1, (6, 6))
    rv, rp = rollout(video, 3, 6, acts), rollout(plain, 3, 6, acts)
    for (ov, _, iv), (op, _, _) in zip(rv, rp, strict=True):
        agent = ~iv["mask"]
        assert 0 < agent.sum() < agent.size
        assert np.array_equal(ov[agent], op[agent])
        assert not np.array_equal(ov[~agent], op[~agent])
    first, last = rv[0], rv[-1]
    both = first[2]["mask"] & last[2]["mask"]
    assert np.abs(first[0][both].astype(int) - last[0][both].astype(int)).mean() > 1.0


def test_color_mask_replaces_blue_background():
    env = envs_py.make("dmc/cheetah_run", distractor="video", mask="color", return_mask=True, videos="test", seed=0)
    _obs, info = env.reset(seed=0)
    assert 0.2 < info["mask"].mean() < 1.0


def test_noisy_sensor_reward_follows_background_brightness():
    kw = {"seed": 5, "videos": "test", "action_repeat": 1, "render_quality": "fast", "sensor_noise": 0.5}
    clean = envs_py.make("dmc/cheetah_run", distractor="video", **kw)
    noisy = envs_py.make("dmc/cheetah_run", distractor="video_noisy_sensor", **kw)
    acts = np.random.default_rng(1).uniform(-1, 1, (5, 6))
    for (_, rc, _), (_, rn, info) in list(zip(rollout(clean, 5, 5, acts), rollout(noisy, 5, 5, acts), strict=True))[1:]:
        brightness = info["factors"]["background"][1]
        assert rn - rc == pytest.approx(0.5 * (2 * brightness - 1), abs=1e-5)
        assert rn != rc


def test_camera_jitter_moves_the_frame():
    kw = {"seed": 2, "videos": "test", "return_mask": True, "render_quality": "fast"}
    still = envs_py.make("dmc/cheetah_run", distractor="video", **kw)
    shaky = envs_py.make("dmc/cheetah_run", distractor="video_camera_jitter", **kw)
    acts = np.zeros((8, 6))
    rs, rj = rollout(still, 2, 8, acts), rollout(shaky, 2, 8, acts)
    assert np.array_equal(rs[0][2]["mask"], rj[0][2]["mask"])  # no offset at reset
    assert not np.array_equal(rs[-1][2]["mask"], rj[-1][2]["mask"])
    assert np.linalg.norm(rj[-1][2]["factors"]["camera"]) > 0


def test_cartpole_light_follows_action():
    env = envs_py.make("cartpole_factors", seed=0)
    env.reset(seed=0)
    for a in [1, 0, 0, 1]:
        obs, _, _, _, info = env.step(a)
        assert np.array_equal(obs[3, 60], LIGHT_COLOURS[a])
        assert info["factors"]["light"][0] == a


def test_cartpole_push_light_shows_the_distractors_last_push():
    """With distractor_pushes="shown" a light in the second cartpole's band shows the push
    that moved it last: stepping its previous state with that push gives its new state
    (unless it fell and was reset). The rest of the frame is the hidden default's, drawn
    from the same random stream."""
    shown, hidden = (envs_py.make("cartpole_factors", seed=3, distractor_pushes=p) for p in ("shown", "hidden"))
    other = _Cartpole()
    other.state = shown.reset(seed=3)[1]["factors"]["distractor"].astype(np.float64)
    hidden.reset(seed=3)
    outside = np.ones((64, 64), bool)
    outside[PUSH_LIGHT] = False
    pushes, resets = set(), 0
    for t in range(100):
        obs, _, term, trunc, info = shown.step(t % 2)
        plain, *_ = hidden.step(t % 2)
        assert np.array_equal(obs[outside], plain[outside])
        light = obs[PUSH_LIGHT]
        push = [i for i, c in enumerate(PUSH_COLOURS) if np.all(light == c)]
        assert len(push) == 1, light[0, 0]
        other.step(push[0])
        after = info["factors"]["distractor"]
        if other.fallen():
            resets += 1
            assert np.all(np.abs(after) <= 0.05)
        else:
            np.testing.assert_allclose(after, other.state, atol=1e-5)
            pushes.add(push[0])
        other.state = after.astype(np.float64)
        if term or trunc:
            shown.reset(seed=t)
            other.state = hidden.reset(seed=t)[1]["factors"]["distractor"].astype(np.float64)
    assert pushes == {0, 1} and resets > 0


def test_cartpole_shaded_by_cover_is_drawn_at_sub_pixel_positions():
    """With shading="cover" each pixel is shaded by the share of it a shape covers, so the
    second cart's drawn centre of mass follows x by 9 px per unit within a hundredth of a
    pixel, far below the whole pixel (0.11 units) that the default allows, and a tilt of a
    tenth of a degree changes the pole's pixels."""

    def draw(x, theta=0.0, how=_draw_cartpole_cover):
        img = np.zeros((64, 64, 3), np.uint8)
        how(img, np.array([x, 0.0, theta, 0.0]), 37, 23, 9.0, 1.6, (200, 90, 220), (240, 140, 250))
        return img

    def cart_centre(x):
        cart = draw(x)[55:57, :, 0].astype(float)  # the cart's two rows, above the rail
        return (cart.sum(0) * (np.arange(64) + 0.5)).sum() / cart.sum()

    for x in [0.003, 0.01, 0.037, -0.05, 0.5]:
        assert cart_centre(x) - cart_centre(0.0) == pytest.approx(9.0 * x, abs=0.01)
    assert not np.array_equal(draw(0.0, 0.0), draw(0.0, np.radians(0.1)))
    assert np.array_equal(draw(0.0, 0.0, _draw_cartpole_pixels), draw(0.003, np.radians(0.1), _draw_cartpole_pixels))
    shaded = envs_py.make("cartpole_factors", seed=0, shading="cover")
    assert not np.array_equal(shaded.reset(seed=0)[0], envs_py.make("cartpole_factors", seed=0).reset(seed=0)[0])


def test_cartpole_reward_and_termination():
    env = envs_py.make("cartpole_factors", seed=1)
    env.reset(seed=1)
    for t in range(200):
        _, r, term, _trunc, info = env.step(1)  # always push right: the pole falls
        if term:
            assert r == 0.0 and t < 100
            break
        assert r == pytest.approx(1.0 + 0.5 * info["factors"]["gauge"][0])
    else:
        pytest.fail("the pole never fell")


def test_cartpole_action_repeat_is_k_physics_steps_with_their_rewards_summed():
    single, repeated = (
        envs_py.make("cartpole_factors", seed=3),
        envs_py.make("cartpole_factors", seed=3, action_repeat=2),
    )
    single.reset(seed=3)
    repeated.reset(seed=3)
    assert repeated.action_repeat == 2 and repeated.steps_per_episode == 250
    for a in [1, 1, 0, 1, 0, 0]:
        r1 = single.step(a)[1] + single.step(a)[1]
        obs, r2, term, _, info = repeated.step(a)
        assert not term and r2 == pytest.approx(r1)
        assert np.array_equal(obs, single.render())
        assert np.array_equal(info["factors"]["cartpole"], single.main.state.astype(np.float32))


def test_vector_env_equals_single_envs():
    n, steps = 2, 30
    acts = np.random.default_rng(0).integers(0, 2, (steps, n))
    vec = envs_py.make_vector("cartpole_factors", n)
    obs, _ = vec.reset(seed=10)
    frames = [obs.copy()]
    rewards = []
    for t in range(steps):
        obs, r, term, trunc, infos = vec.step(acts[t])
        frames.append(np.stack([inf["final_obs"] if (term[i] or trunc[i]) else obs[i] for i, inf in enumerate(infos)]))
        rewards.append(r)
        if term.any() or trunc.any():
            break
    vec.close()
    for i in range(n):
        single = rollout(envs_py.make("cartpole_factors"), 10 + i, len(frames) - 1, acts[:, i])
        assert all(np.array_equal(f[i], s[0]) for f, s in zip(frames, single, strict=True))
        assert all(np.float32(r[i]) == np.float32(s[1]) for r, s in zip(rewards, single[1:], strict=True))


def test_vector_adroit_door_equals_single_envs():
    n, steps = 2, 5
    acts = np.random.default_rng(2).uniform(-1, 1, (steps, n, 28))
    vec = envs_py.make_vector("adroit/door", n)
    obs, _ = vec.reset(seed=4)
    got = [(obs.copy(), None, None)]
    for a in acts:
        obs, r, _, _, infos = vec.step(a)
        got.append((obs.copy(), r.copy(), [inf["success"] for inf in infos]))
    vec.close()
    for i in range(n):
        single = rollout(envs_py.make("adroit/door"), 4 + i, steps, acts[:, i])
        assert all(np.array_equal(g[0][i], s[0]) for g, s in zip(got, single, strict=True))
        assert all(np.float32(g[1][i]) == np.float32(s[1]) for g, s in zip(got[1:], single[1:], strict=True))
        assert all(bool(g[2][i]) == bool(s[2]["success"]) for g, s in zip(got[1:], single[1:], strict=True))


def test_restore_puts_a_copy_back_mid_episode_in_any_later_episode():
    n = 2
    acts = np.random.default_rng(1).integers(0, 2, (200, n))
    vec = envs_py.make_vector("cartpole_factors", n)
    vec.reset(seed=3)
    episode, since = [0] * n, [[] for _ in range(n)]
    for t in range(120):
        obs, _, term, trunc, _ = vec.step(acts[t])
        for i in range(n):
            if term[i] or trunc[i]:
                episode[i] += 1
                since[i] = []
            else:
                since[i].append(acts[t, i])
    assert episode[0] > 0, "the test needs a copy in a later episode"
    after = [vec.step(acts[120 + k])[0].copy() for k in range(3)]
    vec.close()
    fresh = envs_py.make_vector("cartpole_factors", n)
    fresh.reset(seed=0)
    for i in range(n):
        assert np.array_equal(fresh.restore(i, 3 + i, episode[i], since[i]), obs[i])
    again = [fresh.step(acts[120 + k])[0].copy() for k in range(3)]
    fresh.close()
    assert all(np.array_equal(a, b) for a, b in zip(after, again, strict=True))


def test_vector_env_dmc_equals_single_env():
    acts = np.random.default_rng(0).uniform(-1, 1, (3, 1, 6))
    vec = envs_py.make_vector("dmc/cheetah_run", 1, distractor="video", videos="test", render_quality="fast")
    obs, _ = vec.reset(seed=4)
    got = [obs[0].copy()] + [vec.step(a)[0][0].copy() for a in acts]
    vec.close()
    want = rollout(
        envs_py.make("dmc/cheetah_run", distractor="video", videos="test", render_quality="fast"), 4, 3, acts[:, 0]
    )
    assert all(np.array_equal(g, w[0]) for g, w in zip(got, want, strict=True))


def test_vector_worker_error_carries_the_message():
    vec = envs_py.make_vector("cartpole_factors", 1)
    vec.reset(seed=0)
    with pytest.raises(envs_py.vector.EnvError, match="action must be 0 or 1"):
        vec.step([5])
    vec.close()


def test_dead_worker_is_reported():
    vec = envs_py.make_vector("cartpole_factors", 2, timeout=30)
    vec.reset(seed=0)
    vec.procs[1].kill()
    vec.procs[1].join()
    with pytest.raises(envs_py.vector.WorkerDied, match="worker 1"):
        vec.step([0, 1])
    vec.close()


def test_workers_of_a_killed_parent_exit_without_a_traceback():
    # What a SIGKILLed `cip train` leaves: workers whose pipe to the parent is gone. They
    # must exit, and quietly (the stderr they share is the user's terminal).
    import subprocess
    import sys

    script = (
        "import os, signal, envs_py; v = envs_py.make_vector('cartpole_factors', 2); "
        "v.reset(seed=0); v.step([0, 1]); v.step_async([0, 1]); os.kill(os.getpid(), signal.SIGKILL)"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == -9
    assert "Traceback" not in out.stderr, out.stderr


def test_missing_video_directory_is_named(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(VideoError, match=str(missing)):
        envs_py.make("dmc/cheetah_run", distractor="video", videos=str(missing))


def test_corrupt_video_is_named(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    with pytest.raises(VideoError, match="broken.mp4"):
        envs_py.make("cartpole_factors", background="video", videos=str(tmp_path))


def test_unknown_option_and_task_are_named():
    with pytest.raises(ValueError, match="distracter.*did you mean 'distractor'"):
        envs_py.make("dmc/cheetah_run", distracter="video")
    with pytest.raises(ValueError, match="'video_blurry' is not one of"):
        envs_py.make("dmc/cheetah_run", distractor="video_blurry")
    with pytest.raises(ValueError, match="unknown task 'dmc_pixels/cheetah'"):
        envs_py.make("dmc_pixels/cheetah")


def test_an_env_exception_ends_the_episode_and_the_worker_goes_on():
    vec = envs_py.make_vector("cartpole_factors", 2, fault_at_step=3)
    vec.reset(seed=0)
    for _ in range(1, 3):
        *_, infos = vec.step([0, 1])
        assert not any("env_error" in i for i in infos)
    _, _, _, trunc, infos = vec.step([0, 1])
    assert all(trunc) and all("injected fault at step 3" in i["env_error"] for i in infos)
    assert "reset seed 0" in infos[0]["env_error"] and infos[0]["final_obs"].shape == (64, 64, 3)
    _obs, r, _term, trunc, infos = vec.step([0, 1])  # the rebuilt env steps on
    assert not any(trunc) and r[0] > 0
    vec.close()


def test_a_nan_from_the_simulator_is_a_fault_that_never_reaches_the_learner():
    vec = envs_py.make_vector("dmc_state/cartpole_swingup", 2, nan_at_step=4)
    first, _ = vec.reset(seed=0)
    last = first
    for _ in range(1, 4):
        last, r, _, trunc, infos = vec.step(np.zeros((2, 1), np.float32))
        assert not any(trunc) and not any("env_error" in i for i in infos)
    obs, r, _, trunc, infos = vec.step(np.zeros((2, 1), np.float32))
    assert all(trunc) and all(r == 0.0)
    message = infos[0]["env_error"]
    assert "dmc_state/cartpole_swingup" in message and "step 4 of it" in message, message
    assert "reward nan and 5 of 5 observation values not finite" in message, message
    # What the learner sees is finite: the episode's last good observation, then a new one.
    np.testing.assert_array_equal(infos[0]["final_obs"], last[0])
    assert np.isfinite(obs).all() and not np.array_equal(obs[0], last[0])
    *_, trunc, infos = vec.step(np.zeros((2, 1), np.float32))
    assert not any(trunc) and not any("env_error" in i for i in infos)
    vec.close()
