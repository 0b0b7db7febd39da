"""A task outside the paper's three end to end, changing nothing but env.task: `trend train` on
Door-Open writes TensorBoard scalars and evaluation clips (read back with TensorBoard's reader),
`trend eval --video` renders the checkpoint's policy (decoded with PyAV), and both carry provenance."""

import io
import json

import av
import numpy as np
import pytest
import torch
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from services.cli import main
from trend_core.config import TrendConfig
from trend_core.evaluation import evaluate_checkpoint
from trend_core.provenance import PACKAGES
from trend_core.runfolder import RunFolder, config_sections

TASK, EPISODE, CLIP = "door-open-v3", 60, 48
CONFIG = f"""
run = "door"
[env]
task = "{TASK}"
episode_length = {EPISODE}
[reward]
hidden = 32
segment_length = 20
epochs = 2
[query]
interval_steps = 120
per_round = 10
[sac]
batch_size = 32
hidden = 32
seed_steps = 60
[bc]
pretrain_steps = 20
[train]
eval_every = 120
eval_episodes = 1
checkpoint_every = 120
torch_threads = 1
eval_video = true
eval_video_size = {CLIP}
"""


@pytest.fixture(scope="module")
def door_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("door")
    (tmp / "door.toml").write_text(CONFIG)
    run = tmp / "run"
    assert main(["train", "-c", str(tmp / "door.toml"), "--run-dir", str(run), "--steps", "180",
                 "--no-progress"]) == 0
    return run


def test_tensorboard_holds_the_runs_scalars_and_one_clip_per_evaluation(door_run):
    acc = EventAccumulator(str(door_run), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    evals = RunFolder(door_run).read_metrics("eval")
    assert [e["env_steps"] for e in evals] == [0, 120, 180]
    got = [(s.step, s.value) for s in acc.Scalars("eval/success_rate")]
    assert got == [(e["env_steps"], pytest.approx(e["success_rate"])) for e in evals]
    trains = RunFolder(door_run).read_metrics("train")
    assert [s.step for s in acc.Scalars("train/episode_return")] == [r["env_steps"] for r in trains] == [60, 120, 180]
    assert acc.Scalars("train/episode_return")[-1].value == pytest.approx(trains[-1]["episode_return"])
    assert {"reward/clean_ratio", "bc_pretrain/final_loss"} <= set(acc.Tags()["scalars"])
    clips = acc.Images("eval/video")
    assert [c.step for c in clips] == [0, 120, 180]
    gif = Image.open(io.BytesIO(clips[-1].encoded_image_string))
    assert (gif.n_frames, gif.size) == (EPISODE + 1, (CLIP, CLIP))  # the reset frame + one per step


def test_config_json_records_provenance_and_still_validates(door_run):
    doc = json.loads((door_run / "config.json").read_text())
    prov = doc["provenance"]
    assert len(prov["git"]["commit"]) == 40 and isinstance(prov["git"]["dirty"], bool)
    assert set(PACKAGES) <= set(prov["packages"]) and prov["packages"]["mujoco"] is not None
    assert prov["device"]["device"] == "cpu" and prov["python"].count(".") == 2 and prov["host"]
    assert doc["run"] == "door" and doc["env"]["task"] == TASK  # the config's own shape is unchanged
    cfg = TrendConfig.model_validate(config_sections(doc, TrendConfig))
    assert cfg.env.task == TASK and cfg.train.eval_video


def test_a_checkpoint_whose_config_carries_provenance_still_evaluates(door_run, tmp_path):
    ck = RunFolder.load_checkpoint(RunFolder(door_run).latest_checkpoint())
    ck["config"]["provenance"] = json.loads((door_run / "config.json").read_text())["provenance"]
    path = tmp_path / "ckpt.pt"
    torch.save(ck, path)
    res = evaluate_checkpoint(path, episodes=1)
    assert res["task"] == TASK and res["episodes"] == 1 and len(res["successes"]) == 1


def test_trend_eval_video_renders_the_policy_with_success_and_return_per_episode(door_run, tmp_path, capsys):
    ckpt = RunFolder(door_run).latest_checkpoint()
    out = tmp_path / "door.mp4"
    assert main(["eval", str(ckpt), "--video", str(out), "--episodes", "2", "--size", "160"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    with av.open(str(out)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 2 * (EPISODE + 1) and frames[0].shape == (160, 160, 3)
    side = json.loads(out.with_suffix(".json").read_text())
    assert side["frames"] == len(frames) and [e["frames"] for e in side["episodes"]] == [EPISODE + 1] * 2
    assert [e["first_frame"] for e in side["episodes"]] == [0, EPISODE + 1]
    for ep in side["episodes"]:
        assert isinstance(ep["success"], bool) and np.isfinite(ep["return"])
    assert side["success_rate"] == np.mean([e["success"] for e in side["episodes"]])
    assert side["mean_return"] == pytest.approx(np.mean([e["return"] for e in side["episodes"]]))
    # The caption band (white text on black) across the top; the scene below is brighter.
    assert frames[10][:8].mean() < 60 < frames[10][20:].mean()
    assert line["task"] == TASK and line["provenance"]["packages"]["metaworld"]
    assert line["trained_with"] == json.loads((door_run / "config.json").read_text())["provenance"]


def test_a_run_folders_config_json_loads_as_a_config_file(door_run):
    from services.config import load_service_config  # what `trend train -c` loads (all sections)

    cfg = load_service_config(door_run / "config.json", environ={})
    assert cfg.env.task == TASK and cfg.train.eval_video_size == CLIP
