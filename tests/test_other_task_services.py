"""Window-Open, a task outside the paper's three, through the services with nothing but env.task
changed: `trend up` (learner, scripted labeller, actors over Zenoh), the labelling page's clips and
the VLM's images, rendered with the task table's camera and crop."""

from __future__ import annotations

import json

import av
import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from services.bus import trend_pb2 as pb
from services.bus.codec import encode_segment
from services.config import VlmConfig
from services.labeller.human import ClipRenderer
from services.labeller.render import SegmentRenderer
from services.labeller.vlm import VlmImages
from services.launcher import Launcher
from tests.svc_helpers import metrics, status, write_config
from trend_core.demos import expert_policy
from trend_core.envs import MetaWorldEnv, task_spec
from trend_core.segments import SegmentRecorder

TASK, H = "window-open-v3", 20


def _expert_segments(n: int, seed: int = 0):
    """n consecutive H-step segments of the expert, with physics: the window moves between them."""
    env = MetaWorldEnv(TASK, seed=seed, episode_length=H * n)
    policy = expert_policy(TASK)
    obs, out = env.reset(), []
    for _ in range(n):
        rec = SegmentRecorder(H)
        rec.start(obs, env)
        for _ in range(H):
            a = np.clip(policy.get_action(obs.astype(np.float64)), -1, 1).astype(np.float32)
            obs, r, s, _ = env.step(a)
            rec.record(a, obs, r, s, env)
        out.append(rec.emit("a0", 0, 1))
    env.close()
    return out


def test_the_vlm_images_and_the_page_clips_render_window_open_from_its_camera(tmp_path):
    first, later = _expert_segments(4)[0::3]
    images = VlmImages(VlmConfig(model="fake-model", render_size=96, image_size=64), TASK)
    assert images.crop == task_spec(TASK).crop and images.renderer.renderer.camera == task_spec(TASK).camera
    png0, png1 = images.image(first), images.image(later)
    assert png0[:8] == b"\x89PNG\r\n\x1a\n" and png0 != png1  # the arm and the window moved
    images.renderer.close()

    q = pb.PreferenceQuery(run="w", id=5, task=TASK, round=0)
    encode_segment(first, "w", TASK, out=q.seg0)
    encode_segment(later, "w", TASK, out=q.seg1)
    clips = ClipRenderer(TASK, tmp_path / "clips", 64, 20)
    path = clips.clip(5, 1, q.SerializeToString())
    clips.pool.submit(clips._renderer.close).result()  # its GL context belongs to the render thread
    clips.close()
    with av.open(str(path)) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == H + 1 and frames[0].shape == (64, 64, 3)
    direct = SegmentRenderer(TASK, 64, 64)  # the same camera straight from the physics, before H.264
    want = direct.frames(later, [-1])[0].astype(float)
    direct.close()
    assert np.abs(frames[-1].astype(float) - want).mean() < 8  # lossy codec: close, not equal


@pytest.mark.slow
def test_trend_up_runs_window_open_with_only_env_task_changed(tmp_path):
    conf = write_config(tmp_path / "c.toml", run="w", steps=600, label_timeout=30)
    la = Launcher(str(conf), tmp_path / "up", actors=1, steps=600,
                  extra_env={"MUJOCO_GL": "egl", "TREND_ENV__TASK": TASK})
    assert la.run(display=False, max_wall_s=300) == 0
    st = status(la.run_dir)
    assert st["done"] and st["env_steps"] >= 600
    rounds = metrics(la.run_dir, "reward")
    assert len(rounds) >= 2 and all(r["abandoned"] == 0 for r in rounds) and st["labels"] > 0
    assert metrics(la.run_dir, "eval")
    doc = json.loads((la.run_dir / "config.json").read_text())
    assert doc["env"]["task"] == TASK and doc["provenance"]["git"]["commit"]
    # The learner's and the labeller's metrics both reached TensorBoard.
    learner = EventAccumulator(str(la.run_dir))
    learner.Reload()
    assert {"eval/success_rate", "reward/clean_ratio"} <= set(learner.Tags()["scalars"])
    labeller = EventAccumulator(str(la.run_dir / "labeller"))
    labeller.Reload()
    assert labeller.Scalars("labeller/labels")[-1].value == st["labels"]
