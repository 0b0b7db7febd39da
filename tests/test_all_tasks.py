"""Every row of the task table against the real Meta-World env: the env builds with the sizes the
row gives, the row's camera exists, the scripted expert runs, a demo saves and loads, and a frame
re-rendered from captured physics in another env is pixel-exact. A sample of steps per task keeps
this fast; the experts' full-episode success is measured by `trend tasks --measure`."""

import json

import mujoco
import numpy as np
import pytest

from services.cli import main
from trend_core import expert_success
from trend_core.demos import Demos, expert_policy, rollout_expert
from trend_core.envs import TASK_NAMES, FrameRenderer, MetaWorldEnv, restore, task_spec

STEPS = 30  # expert steps per task (the arm has moved by then in every task)
CAPTURE_AT = (4, STEPS - 1)  # steps whose frames are re-rendered
SIZE = 48


def test_the_table_holds_all_50_meta_world_v3_tasks_and_the_papers_demo_counts():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert set(TASK_NAMES) == set(ALL_V3_ENVIRONMENTS) and len(TASK_NAMES) == 50
    counts = {t: task_spec(t).num_demos for t in TASK_NAMES}
    assert (counts.pop("button-press-v3"), counts.pop("drawer-open-v3"), counts.pop("hammer-v3")) == (1, 2, 3)
    assert set(counts.values()) == {1}


@pytest.mark.parametrize("task", TASK_NAMES)
def test_task_builds_runs_its_expert_saves_a_demo_and_rerenders_pixel_exactly(task, tmp_path):
    spec = task_spec(task)
    assert spec.instruction.startswith("to ") and len(spec.instruction) > 10
    l, t, r, b = spec.crop
    assert 0 <= l < r <= 1 and 0 <= t < b <= 1

    env = MetaWorldEnv(task, seed=5, episode_length=STEPS)
    assert (env.obs_dim, env.act_dim) == (spec.obs_dim, spec.act_dim)
    assert mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, spec.camera) >= 0
    policy = expert_policy(task)
    renderer = FrameRenderer(env, SIZE, SIZE)  # the task's camera
    obs, done, captured = env.reset(), False, []
    assert obs.shape == (spec.obs_dim,)
    while not done:
        a = np.clip(policy.get_action(obs.astype(np.float64)), -1, 1)
        assert a.shape == (spec.act_dim,) and np.isfinite(a).all()
        obs, _r, _s, done = env.step(a)
        if env.t - 1 in CAPTURE_AT:
            captured.append((env.placement(), env.capture(), renderer.render()))
    assert env.t == STEPS and len(captured) == len(CAPTURE_AT)
    renderer.close()
    env.close()

    # Another env of the task, another seed (another placement): restored, it renders the same pixels.
    other = MetaWorldEnv(task, seed=999)
    other.reset()
    again = FrameRenderer(other, SIZE, SIZE)
    assert not np.array_equal(again.render(), captured[-1][2])
    for placement, state, frame in captured:
        restore(other, placement, state)
        assert np.array_equal(again.render(), frame)
    again.close()
    other.close()

    o, a, rew, ok = rollout_expert(task, 7, env=MetaWorldEnv(task, 7, episode_length=STEPS))
    path = tmp_path / "demo.npz"
    Demos(task, [o], [a], [rew], [ok], [7]).save(path)
    back = Demos.load(path, task)
    assert back.task == task and back.seeds == [7] and back.successes == [ok]
    assert np.array_equal(back.obs[0], o) and np.array_equal(back.actions[0], a)
    tr = back.transitions()
    assert tr["obs"].shape == (STEPS, spec.obs_dim) and tr["act"].shape == (STEPS, spec.act_dim)


def test_measured_expert_success_covers_every_task_and_trend_tasks_prints_it(capsys):
    rates = expert_success.load()
    assert set(rates) == set(TASK_NAMES)
    assert all(r["episodes"] >= 10 and 0 <= r["successes"] <= r["episodes"] for r in rates.values())
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out.splitlines()
    rows = [line for line in out if line.startswith("| ") and line.endswith("|")][1:]  # minus the header
    assert len(rows) == 50
    r = rates["door-open-v3"]
    row = f"| door-open-v3 | 1 | {task_spec('door-open-v3').camera} | 39 / 4 | {r['successes']}/{r['episodes']} |"
    assert row in rows[TASK_NAMES.index("door-open-v3")]
    weak = [t for t, r in rates.items() if r["success_rate"] < expert_success.WEAK]
    assert out[-1].startswith("experts below 80% success:")
    for t in weak:
        assert f"{t} ({rates[t]['success_rate']:.0%})" in out[-1]
    assert main(["tasks", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["hammer-v3"]["num_demos"] == 3 and doc["hammer-v3"]["expert_success"] == rates["hammer-v3"]


def test_measuring_an_expert_counts_seeded_episodes_and_the_cache_round_trips(tmp_path):
    a = expert_success.measure("reach-v3", episodes=2, seed=0)
    assert a == expert_success.measure("reach-v3", episodes=2, seed=0)  # seeded: the same episodes
    assert a["episodes"] == 2 and a["successes"] == round(a["success_rate"] * 2)
    assert a["successes"] == 0 or 0 < a["median_steps_to_success"] <= 500
    expert_success.save({"reach-v3": a}, tmp_path / "rates.json")
    doc = json.loads((tmp_path / "rates.json").read_text())
    assert doc["measured_with"]["mujoco"] == mujoco.__version__ and expert_success.load(tmp_path / "rates.json") == {
        "reach-v3": a}


def test_the_readme_shows_what_trend_tasks_prints(capsys):
    from pathlib import Path

    assert main(["tasks"]) == 0
    printed = [line for line in capsys.readouterr().out.splitlines() if line]
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text().splitlines()
    start = readme.index(printed[0])
    assert readme[start:start + len(printed) - 1] == printed[:-1]  # the table, row for row
    assert f"`{printed[-1]}`" in readme  # and the line naming the weak experts
