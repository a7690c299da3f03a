"""shared.envs: env facts, discrete action grids, the fast renderer, LucidEnv and FrameStacker.

Real MuJoCo throughout (small envs, few steps); behaviour only, no timings.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import replace

import numpy as np
import pytest

import shared.envs as envs
from actor.self_play import SelfPlay
from shared.config import EnvConfig, preset
from shared.envs import (
    EnvError,
    FrameStacker,
    LucidEnv,
    decisions_per_episode,
    grid_index,
    make_spec,
    nearest_action_index,
)

PENDULUM = "InvertedPendulum-v5"


def _pendulum_state(**kw) -> EnvConfig:
    return EnvConfig(env_id=PENDULUM, obs_mode="state", bins=5, **kw)


def _make(cfg: EnvConfig, seed: int = 0) -> LucidEnv:
    return LucidEnv(cfg, make_spec(cfg), seed=seed)


# -- validation -------------------------------------------------------------------------------


def test_unknown_env_id_is_refused_naming_it_and_listing_mujoco_ids():
    with pytest.raises(EnvError) as info:
        make_spec(EnvConfig(env_id="Hoper-v5"))
    msg = str(info.value)
    assert "unknown gymnasium id 'Hoper-v5'" in msg
    assert "Hopper-v5" in msg and "Humanoid-v5" in msg  # the registered MuJoCo ids are listed


def test_non_mujoco_env_id_is_refused():
    with pytest.raises(EnvError, match="'CartPole-v1' is a gymnasium env but not a MuJoCo one"):
        make_spec(EnvConfig(env_id="CartPole-v1"))


def test_impossible_grid_is_refused_with_the_joint_count_before_any_table(monkeypatch):
    def no_table(*args, **kwargs):
        raise AssertionError("the grid table must not be built")

    monkeypatch.setattr(envs, "grid_action_table", no_table)
    with pytest.raises(EnvError) as info:
        make_spec(EnvConfig(env_id="Humanoid-v5", bins=4))
    msg = str(info.value)
    assert "4^17 = 17179869184 joint actions exceed env.max_joint_actions=4096" in msg
    assert "env.action_mode=codebook" in msg and "lucidzero codebook" in msg


@pytest.mark.parametrize("field, value, text", [
    ("obs_mode", "rgb", "env.obs_mode"),
    ("action_mode", "bins", "env.action_mode"),
    ("bins", 1, "env.bins"),
])
def test_bad_config_values_are_refused_naming_the_field(field, value, text):
    with pytest.raises(EnvError, match=text):
        make_spec(EnvConfig(env_id=PENDULUM, **{field: value}))


# -- spec and grid ----------------------------------------------------------------------------


def test_spec_facts_come_from_the_env():
    spec = make_spec(EnvConfig(env_id="Hopper-v5", obs_mode="pixels", image_size=32,
                               frame_stack=3, bins=3))
    assert spec.act_dim == 3 and spec.num_actions == 27
    assert spec.frame_shape == (32, 32, 3) and spec.frame_dtype is np.uint8
    assert spec.stacked_shape == (9, 32, 32)
    assert spec.action_table.dtype == np.float32 and spec.action_table.shape == (27, 3)
    np.testing.assert_array_equal(spec.action_low, -np.ones(3, np.float32))
    np.testing.assert_array_equal(spec.action_high, np.ones(3, np.float32))
    assert not spec.action_table.flags.writeable  # the shared action set cannot be edited

    state = make_spec(EnvConfig(env_id="Hopper-v5", obs_mode="state", frame_stack=3))
    assert state.frame_shape == (11,) and state.frame_dtype is np.float32
    assert state.frame_stack == 1 and state.stacked_shape == (11,)


def test_grid_order_is_itertools_product_first_actuator_slowest():
    spec = make_spec(EnvConfig(env_id="Hopper-v5", bins=3))
    values = [-1.0, 0.0, 1.0]
    expected = np.array(list(itertools.product(values, repeat=3)), np.float32)
    np.testing.assert_allclose(spec.action_table, expected, atol=1e-6)
    # Row 1 changes only the last actuator; row 9 only the first (bins**2 rows later).
    np.testing.assert_allclose(spec.action_table[1], [-1, -1, 0], atol=1e-6)
    np.testing.assert_allclose(spec.action_table[9], [0, -1, -1], atol=1e-6)
    for bins_ in itertools.product(range(3), repeat=3):
        row = spec.action_table[grid_index(np.array(bins_), 3)]
        np.testing.assert_allclose(row, [values[b] for b in bins_], atol=1e-6)


def test_grid_round_trip_and_range_ends():
    spec = make_spec(EnvConfig(env_id=PENDULUM, bins=5))  # one actuator, range [-3, 3]
    np.testing.assert_allclose(spec.action_table[:, 0], [-3, -1.5, 0, 1.5, 3], atol=1e-6)
    assert spec.action_table[0, 0] == spec.action_low[0]
    assert spec.action_table[-1, 0] == spec.action_high[0]
    hopper = make_spec(EnvConfig(env_id="Hopper-v5", bins=4))
    indices = np.arange(hopper.num_actions)
    np.testing.assert_array_equal(nearest_action_index(hopper.action_table, hopper.action_table),
                                  indices)
    np.testing.assert_array_equal(hopper.action_table.min(0), hopper.action_low)
    np.testing.assert_array_equal(hopper.action_table.max(0), hopper.action_high)


# -- rendering --------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["InvertedPendulum-v5", "Hopper-v5"])
def test_pixel_frames_have_the_right_shape_and_show_the_robot(env_id):
    cfg = EnvConfig(env_id=env_id, obs_mode="pixels", image_size=64, bins=3)
    env = _make(cfg)
    try:
        frame = env.reset()
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
        assert frame.std() > 8.0  # not one flat colour
        assert (frame.max(-1) > 40).sum() > 100  # lit: many pixels well above black
        # Moving the robot changes many pixels: the robot is drawn, not just background.
        qpos, qvel = env.get_state()
        moved = qpos.copy()
        moved[0] += 0.8  # cart along the rail / hopper's torso along x
        moved[-1] += 0.2 if env_id == PENDULUM else 0.0  # both cameras follow x, so also
        if env_id == "Hopper-v5":  # tilt the pole / the torso
            moved[2] += 1.0
        env.set_state(moved, qvel)
        other = env.render_rgb()
        assert (np.abs(other.astype(int) - frame).max(-1) > 30).sum() > 50
        env.set_state(qpos, qvel)  # set_state restores the picture exactly
        np.testing.assert_array_equal(env.render_rgb(), frame)
        big = env.render_rgb(128)
        assert big.shape == (128, 128, 3) and big.dtype == np.uint8 and big.std() > 8.0
    finally:
        env.close()


def test_pendulum_camera_follows_the_cart_and_shows_small_tilts():
    # The pole stays centred wherever the cart is on the rail, and a 0.02 rad tilt (a tenth of
    # the angle that ends an episode) changes pixels at 64x64.
    cfg = EnvConfig(env_id=PENDULUM, obs_mode="pixels", image_size=64, bins=3)
    env = _make(cfg)
    try:
        env.reset()
        _, qvel = env.get_state()

        def pole_columns(x: float, angle: float) -> np.ndarray:
            env.set_state(np.array([x, angle]), qvel)
            f = env.render_rgb().astype(int)
            teal = (f[..., 1] > 60) & (f[..., 2] > 60) & (f[..., 0] < 60)  # the pole's colour
            return teal

        upright = pole_columns(0.0, 0.0)
        assert upright.sum() > 60  # the pole is drawn large: ~44 px tall
        cols = np.nonzero(upright.any(0))[0]
        for x in (-0.6, 0.5):
            shifted = np.nonzero(pole_columns(x, 0.0).any(0))[0]
            assert abs(shifted.mean() - cols.mean()) <= 1.0, (x, cols, shifted)
        tilted = pole_columns(0.0, 0.02)
        assert (tilted != upright).sum() >= 4
    finally:
        env.close()


def test_pendulum_ruler_shows_where_the_cart_is_and_that_it_moves():
    # The camera follows the cart, so without the ruler a frame is the same wherever the cart is
    # and a moving cart looks still. The ruler's marks (drawn above the pole's tip, coloured from
    # magenta at x = -1 to yellow at x = +1) slide through the frame as the cart moves.
    cfg = EnvConfig(env_id=PENDULUM, obs_mode="pixels", image_size=64, bins=3)
    env = _make(cfg)
    try:
        env.reset()
        _, qvel = env.get_state()

        def strip(x: float) -> np.ndarray:
            env.set_state(np.array([x, 0.0]), qvel)
            return env.render_rgb()[:12].astype(int)  # the top rows: marks, no pole

        def marks(f: np.ndarray) -> np.ndarray:
            return f[(f[..., 0] > 120)]  # lit mark pixels (red is high in every mark)

        left, right = marks(strip(-0.5)), marks(strip(0.5))
        assert len(left) > 40 and len(right) > 40  # ~7 marks of ~3x6 px in view
        # Green rises and blue falls with x: the colour says where the cart is.
        assert right[:, 1].mean() > left[:, 1].mean() + 60
        assert right[:, 2].mean() < left[:, 2].mean() - 60
        # A 3 cm move (a cart at 0.75 m/s between two frames) changes the strip.
        a, b = strip(0.0), strip(0.03)
        assert (np.abs(a - b).max(-1) > 60).sum() >= 10
        # The same camera without the ruler draws nothing there.
        plain = envs._FastRenderer(env._model, 64, replace(envs.camera_view(PENDULUM), ruler=None))
        try:
            assert len(marks(plain.render(env._data)[:12].astype(int))) == 0
        finally:
            plain.close()
    finally:
        env.close()


def test_hopper_camera_knobs_draw_it_larger_and_show_its_height():
    # env.camera_distance and env.camera_lookat_z: closer, the Hopper fills more of the frame;
    # at a fixed look-at height a raised body moves up in the frame, where the task's own
    # camera follows the centre of mass up and draws it in the same rows.
    base = EnvConfig(env_id="Hopper-v5", obs_mode="pixels", image_size=64, bins=3)
    moved = replace(base, camera_distance=2.1, camera_lookat_z=0.85)

    def body_rows(cfg: EnvConfig, lift: float) -> np.ndarray:
        env = _make(cfg)
        try:
            env.reset()
            qpos, qvel = env.get_state()
            qpos = qpos.copy()
            qpos[1] += lift
            env.set_state(qpos, qvel)
            f = env.render_rgb().astype(int)
            body = (f[..., 0] - f[..., 2]) > 40  # brown and orange; floor and sky are grey
            return np.nonzero(body.any(1))[0]
        finally:
            env.close()

    own, close = body_rows(base, 0.0), body_rows(moved, 0.0)
    assert len(close) >= len(own) + 8, (len(own), len(close))  # 44 rows tall against 53
    assert close.min() >= 1 and close.max() <= 62  # the whole standing body stays in frame
    assert abs(body_rows(base, 0.15).min() - own.min()) <= 1  # the tracking camera rises along
    assert body_rows(moved, 0.15).min() <= close.min() - 3  # the fixed height shows the lift
    # The defaults are the task's own camera, and a camera that is not a task's is refused.
    assert envs.camera_view("Hopper-v5", 0.0, 0.0) is envs.camera_view("Hopper-v5")
    with pytest.raises(EnvError, match="camera_distance"):
        make_spec(replace(moved, camera_distance=-1.0))
    with pytest.raises(EnvError, match="no camera of its own"):  # an id outside the families
        envs.camera_view("MyRobot-v0", 2.0, 0.0)


def test_floor_contrast_quiets_the_checkerboard_and_leaves_the_physics_alone():
    # env.floor_contrast 0.3: the floor's squares stay visible but their spread of grey falls
    # ~3x, the body is drawn as before, and the simulation gives the same states and rewards.
    base = EnvConfig(env_id="HalfCheetah-v5", obs_mode="pixels", image_size=64, bins=3)
    quiet = replace(base, floor_contrast=0.3)

    def run(cfg: EnvConfig) -> tuple[np.ndarray, list[float], np.ndarray]:
        env = _make(cfg, seed=3)
        try:
            env.reset()
            rewards = [env.step(a)[1] for a in (0, 5, 11, 20)]
            return env.render_rgb().astype(int), rewards, env.get_state()[0]
        finally:
            env.close()

    (f1, r1, q1), (f2, r2, q2) = run(base), run(quiet)
    assert r1 == r2
    np.testing.assert_array_equal(q1, q2)
    floor = (np.abs(f1[..., 0] - f1[..., 2]) < 12) & (np.arange(64)[:, None] > 40)  # grey, low
    assert floor.sum() > 300
    spread1, spread2 = f1[floor].std(), f2[floor].std()
    assert 0.2 * spread1 < spread2 < 0.45 * spread1, (spread1, spread2)
    body = (f1[..., 0] - f1[..., 2]) > 40  # the cheetah: brown and pink, never grey
    assert body.sum() > 40
    assert np.abs(f1[body] - f2[body]).mean() < 8
    # A task without a textured floor, or a contrast outside [0, 1], is refused up front.
    with pytest.raises(EnvError, match="no textured floor"):
        make_spec(EnvConfig(env_id=PENDULUM, obs_mode="pixels", bins=3, floor_contrast=0.5))
    with pytest.raises(EnvError, match="floor_contrast"):
        make_spec(replace(base, floor_contrast=1.5))


def test_same_seed_gives_the_same_frames_and_rewards():
    cfg = EnvConfig(env_id="Hopper-v5", obs_mode="pixels", image_size=32, bins=3)
    spec = make_spec(cfg)
    a, b, c = LucidEnv(cfg, spec, seed=7), LucidEnv(cfg, spec, seed=7), LucidEnv(cfg, spec, seed=8)
    try:
        fa, fb = a.reset(), b.reset()
        c.reset()
        np.testing.assert_array_equal(fa, fb)
        assert not np.array_equal(a.get_state()[0], c.get_state()[0])  # another seed differs
        for t in range(10):
            oa, ra, ta, _ = a.step(t % spec.num_actions)
            ob, rb, tb, _ = b.step(t % spec.num_actions)
            np.testing.assert_array_equal(oa, ob)
            assert ra == rb and ta == tb
            if ta:
                break
    finally:
        for env in (a, b, c):
            env.close()


def test_state_observations_are_float32_vectors_and_reproducible():
    cfg = _pendulum_state()
    a, b = _make(cfg, seed=3), _make(cfg, seed=3)
    try:
        oa, ob = a.reset(), b.reset()
        assert oa.shape == (4,) and oa.dtype == np.float32
        np.testing.assert_array_equal(oa, ob)
        # Later episodes continue the seeded generator, so they are reproducible too.
        np.testing.assert_array_equal(a.reset(), b.reset())
    finally:
        a.close()
        b.close()


# -- episode rules ----------------------------------------------------------------------------


def test_time_limit_truncates_at_max_episode_steps():
    env = _make(_pendulum_state(max_episode_steps=5))
    try:
        env.reset()
        for t in range(1, 6):
            _, reward, terminated, truncated = env.step(2)  # zero force: the pole stays up
            assert not terminated and reward == 1.0
            assert truncated == (t == 5)
        with pytest.raises(EnvError, match="call reset"):
            env.step(2)
        env.reset()
        assert env.episode_steps == 0
    finally:
        env.close()


@pytest.mark.parametrize("repeat,decisions", [(2, 3), (3, 2), (5, 1), (7, 1)])
def test_time_limit_counts_simulator_steps_at_any_action_repeat(repeat, decisions):
    """max_episode_steps is in simulator steps: 5 of them are ceil(5 / repeat) decisions, so a
    1000-step episode (and its return) is the same length at any repeat; self-play counts
    each decision as `repeat` env steps."""
    cfg = _pendulum_state(max_episode_steps=5, action_repeat=repeat)
    assert decisions_per_episode(cfg) == decisions
    env = _make(cfg)
    try:
        env.reset()
        for t in range(1, decisions + 1):
            _, reward, terminated, truncated = env.step(2)
            assert not terminated and reward == float(repeat)
            assert truncated == (t == decisions)
        assert env.episode_steps == decisions
    finally:
        env.close()
    run = replace(preset("inverted-pendulum"), env=replace(cfg, max_episode_steps=1000))
    spec = make_spec(run.env)
    sp = SelfPlay(run, spec, None, num_envs=2, seed=0, mode="random")
    try:
        stats, _ = sp.play_move()
        assert stats.env_steps == 2 * repeat and sp.env_steps == 2 * repeat
    finally:
        sp.close()


def test_action_index_out_of_range_is_refused():
    env = _make(_pendulum_state())
    try:
        env.reset()
        with pytest.raises(EnvError, match="outside 0..4"):
            env.step(5)
    finally:
        env.close()


def test_action_repeat_sums_rewards_and_stops_on_termination():
    # Full force (index 4) topples the pendulum: gymnasium gives 1, 1, then 0 with termination
    # at simulator step 3.
    single = _make(_pendulum_state())
    single.reset()
    rewards, obs = [], []
    terminated = False
    while not terminated:
        o, r, terminated, _ = single.step(4)
        rewards.append(r)
        obs.append(o)
    single.close()
    assert 2 <= len(rewards) <= 20

    # Repeat 2: agent step 1 sums simulator steps 1-2, exactly as two single steps.
    two = _make(_pendulum_state(action_repeat=2))
    two.reset()
    o, r, term, _ = two.step(4)
    assert r == pytest.approx(sum(rewards[:2])) and term == (len(rewards) == 2)
    np.testing.assert_array_equal(o, obs[1])
    two.close()

    # One agent step covering more simulator steps than the episode lasts stops at termination.
    many = _make(_pendulum_state(action_repeat=len(rewards) + 5))
    many.reset()
    o, r, term, trunc = many.step(4)
    assert term and not trunc
    assert r == pytest.approx(sum(rewards))
    np.testing.assert_array_equal(o, obs[-1])  # the observation at termination, not later
    many.close()


# -- frame stacking ---------------------------------------------------------------------------


def _frame(value: int) -> np.ndarray:
    f = np.zeros((4, 5, 3), np.uint8)
    f[..., 0], f[..., 1], f[..., 2] = value, value + 1, value + 2  # channels distinguishable
    return f


def test_frame_stacker_fills_with_the_first_frame_and_keeps_the_last_k():
    fs = FrameStacker(3)
    first = _frame(10)
    s = fs.reset(first)
    assert s.shape == (9, 4, 5) and s.dtype == np.uint8
    np.testing.assert_array_equal(s, np.concatenate([first.transpose(2, 0, 1)] * 3))
    for v in (20, 30, 40):
        s = fs.push(_frame(v))
    # Oldest first, channels-first: rows 0-2 are frame 20's RGB, rows 6-8 frame 40's.
    np.testing.assert_array_equal(s[0:3], _frame(20).transpose(2, 0, 1))
    np.testing.assert_array_equal(s[6:9], _frame(40).transpose(2, 0, 1))
    np.testing.assert_array_equal(s[:, 0, 0], [20, 21, 22, 30, 31, 32, 40, 41, 42])
    # The stacker keeps copies: changing a pushed frame later does not change the stack.
    f = _frame(50)
    fs.push(f)
    f[:] = 0
    assert fs.stacked()[6:9].min() == 50


def test_frame_stacker_for_state_returns_the_newest_vector():
    fs = FrameStacker(1)
    fs.reset(np.zeros(4, np.float32))
    s = fs.push(np.arange(4, dtype=np.float32))
    assert s.dtype == np.float32 and s.shape == (4,)
    np.testing.assert_array_equal(s, np.arange(4))
    with pytest.raises(EnvError, match="before reset"):
        FrameStacker(2).push(np.zeros(4, np.float32))


def test_frame_stacker_matches_spec_stacked_shape_on_real_frames():
    cfg = EnvConfig(env_id=PENDULUM, obs_mode="pixels", image_size=32, frame_stack=2, bins=3)
    spec = make_spec(cfg)
    env = LucidEnv(cfg, spec, seed=0)
    try:
        fs = FrameStacker(spec.frame_stack)
        assert fs.reset(env.reset()).shape == spec.stacked_shape
        assert fs.push(env.step(1)[0]).shape == spec.stacked_shape
    finally:
        env.close()


def test_mujoco_warnings_reach_the_log_once_each(caplog):
    """MuJoCo's compiler warning about HalfCheetah's `settotalmass` comes with every env made
    (every evaluation makes new ones): the log gets it once at WARNING, repeats at DEBUG."""
    envs._warned.clear()
    caplog.set_level(logging.DEBUG, logger="mujoco")
    cfg = EnvConfig(env_id="HalfCheetah-v5", obs_mode="state", bins=2)
    for seed in range(3):
        _make(cfg, seed=seed).close()
    got = [(r.levelname, r.getMessage()) for r in caplog.records if r.name == "mujoco"]
    assert got, "no MuJoCo warning seen (has gymnasium's half_cheetah.xml changed?)"
    warned = [m for lvl, m in got if lvl == "WARNING"]
    assert len(warned) == len(set(warned)) >= 1
    assert any("settotalmass" in m for m in warned)
    assert any(lvl == "DEBUG" for lvl, _ in got)


def test_restore_goes_on_from_a_recorded_step_with_its_time_limit():
    """restore(qpos, qvel, t): the episode goes on from decision t (its rewards are those of the
    recorded play), and the time limit counts from t; before any reset() it is refused."""
    cfg = EnvConfig(env_id="HalfCheetah-v5", obs_mode="state", bins=3, max_episode_steps=12)
    spec = make_spec(cfg)
    env = LucidEnv(cfg, spec, seed=0)
    try:
        with pytest.raises(EnvError, match="reset"):
            env.restore(np.zeros(9), np.zeros(9), 0)  # HalfCheetah: nq = nv = 9
        env.reset()
        states, rewards = [], []
        for i in range(12):
            states.append(env.get_state())
            _, r, _, trunc = env.step(i % spec.num_actions)
            rewards.append(r)
        assert trunc
        env.restore(*states[7], 7)
        got = []
        for i in range(7, 12):
            _, r, _, trunc = env.step(i % spec.num_actions)
            got.append(r)
        np.testing.assert_allclose(got, rewards[7:], rtol=0, atol=1e-9)
        assert trunc  # 12 decisions in all, counted from the restored step
    finally:
        env.close()
