"""Meta-World factory: fresh seeded positions, and re-rendering from captured physics state."""

import numpy as np
import pytest

from trend_core.envs import TASK_NAMES, FrameRenderer, MetaWorldEnv, restore


def _goal_positions(env: MetaWorldEnv, n: int) -> list[np.ndarray]:
    return [env.reset()[36:39].copy() for _ in range(n)]


def test_each_reset_draws_fresh_positions_and_seeds_reproduce_them():
    a = _goal_positions(MetaWorldEnv("button-press-v3", seed=3), 4)
    b = _goal_positions(MetaWorldEnv("button-press-v3", seed=3), 4)
    c = _goal_positions(MetaWorldEnv("button-press-v3", seed=4), 4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert len({tuple(np.round(x, 6)) for x in a}) == 4  # no repeats across resets
    assert not np.array_equal(a[0], c[0])


def test_episode_is_500_steps_and_ends_by_truncation():
    env = MetaWorldEnv("drawer-open-v3", seed=0)
    env.reset()
    steps, done = 0, False
    while not done:
        _, r, s, done = env.step(np.zeros(4))
        steps += 1
        assert 0.0 <= r <= 10.0
    assert steps == 500


def test_unknown_task_is_rejected_with_the_choices():
    with pytest.raises(ValueError, match=r"did you mean reach-v3.*`trend tasks` lists the 50"):
        MetaWorldEnv("reach-v2", seed=0)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_frame_rerendered_from_captured_state_matches_the_live_frame(task):
    live = MetaWorldEnv(task, seed=11)
    live.reset()
    rng = np.random.default_rng(0)
    for _ in range(25):
        live.step(rng.uniform(-1, 1, 4))
    state, placement = live.capture(), live.placement()
    r_live = FrameRenderer(live, 96, 96)
    frame_live = r_live.render()

    other = MetaWorldEnv(task, seed=999)  # different seed: different object placement
    other.reset()
    r_other = FrameRenderer(other, 96, 96)
    assert not np.array_equal(r_other.render(), frame_live)
    restore(other, placement, state)
    frame_again = r_other.render()
    assert frame_again.shape == (96, 96, 3) and frame_again.dtype == np.uint8
    assert np.array_equal(frame_again, frame_live)
    r_live.close()
    r_other.close()


def test_frames_are_upright():
    env = MetaWorldEnv("button-press-v3", seed=0)
    env.reset()
    r = FrameRenderer(env, 64, 64, camera="corner")
    frame = r.render().astype(float)
    r.close()
    # The corner camera looks down on the table: the bright table fills the lower half, the dark
    # background the upper half. Upside-down frames invert that.
    assert frame[32:].mean() > frame[:32].mean()

@pytest.mark.parametrize("task", ["hammer-v3", "drawer-open-v3"])
def test_recorded_segment_physics_equals_the_live_state_field_by_field(task):
    # The recorder keeps each step's state with one mj_getState call; split back, every step must
    # be exactly what the live simulator held, across segment boundaries and a new episode.
    from trend_core.segments import SegmentRecorder

    env = MetaWorldEnv(task, seed=5, episode_length=12)
    rng = np.random.default_rng(1)
    rec = SegmentRecorder(5)
    for _episode in range(2):
        obs = env.reset()
        rec.start(obs, env)
        live, done, t = [env.capture()], False, 0
        while not done:
            a = rng.uniform(-1, 1, 4).astype(np.float32)
            obs, r, s, done = env.step(a)
            t += 1
            rec.record(a, obs, r, s, env)
            live.append(env.capture())
            if rec.full or done:
                seg = rec.emit("a0", 0, 0)
                for i, step in enumerate(live):
                    for f in ("qpos", "qvel", "mocap_pos", "mocap_quat"):
                        np.testing.assert_array_equal(getattr(seg.physics, f)[i], getattr(step, f))
                np.testing.assert_array_equal(seg.physics.body_pos, env.placement().body_pos)
                rec.start(obs, env, t0=t)
                live = [env.capture()]
    # emitted arrays are the segment's own, not views of the recorder's reused buffers
    assert seg.physics.qpos.base is None and seg.physics.mocap_quat.flags.owndata
