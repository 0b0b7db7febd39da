"""Metrics sinks: TensorBoard's own reader sees what the run folder logged (and a resume's rewrite),
a sink is one file, the labeller's status goes through the same sinks."""

import importlib.util
import io
import json

import numpy as np
import pytest
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from services.config import load_service_config
from services.labeller.service import LabellerService
from trend_core.config import ConfigError, load_config
from trend_core.runfolder import RunFolder


def _reader(path) -> EventAccumulator:
    acc = EventAccumulator(str(path), size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    return acc


@pytest.mark.parametrize("writers_before", [0, 9], ids=["first-writer", "tenth-writer"])
def test_tensorboard_reads_every_eval_and_a_resume_drops_what_came_after_the_checkpoint(tmp_path, monkeypatch,
                                                                                        writers_before):
    """Also when the process has opened other writers before (the whole suite in one process): the
    resumed writer's file, the tenth, still sorts after the ninth it resumes within one second."""
    import itertools

    from trend_core.sinks import tensorboard as tb

    monkeypatch.setattr(tb, "_WRITERS", itertools.count(writers_before))
    monkeypatch.setattr(tb.time, "time", lambda: 1_800_000_000.0)  # both writers open in the same second
    run = RunFolder(tmp_path)
    for step, rate in ((0, 0.1), (100, 0.2), (200, 0.9)):
        run.log("eval", env_steps=step, success_rate=rate, mean_return=10 * rate, note="text is not a scalar")
    run.log("train", env_steps=200, episode=3, episode_success=True, loss=float("nan"))
    acc = _reader(tmp_path)
    assert [(e.step, round(e.value, 6)) for e in acc.Scalars("eval/success_rate")] == [(0, 0.1), (100, 0.2),
                                                                                       (200, 0.9)]
    tags = set(acc.Tags()["scalars"])
    assert {"eval/mean_return", "train/episode", "train/episode_success"} <= tags
    assert not {"eval/note", "train/loss", "eval/env_steps"} & tags  # text, NaN, the x-axis itself

    # A process resumed from the checkpoint at 100 logs 200 again: readers see the new value only.
    run.close()
    resumed = RunFolder(tmp_path)
    resumed.truncate_metrics_after(100)
    resumed.log("eval", env_steps=200, success_rate=0.5, mean_return=5.0)
    acc = _reader(tmp_path)
    assert [(e.step, round(e.value, 6)) for e in acc.Scalars("eval/success_rate")] == [(0, 0.1), (100, 0.2),
                                                                                       (200, 0.5)]
    assert [r["success_rate"] for r in resumed.read_metrics("eval")] == [0.1, 0.2, 0.5]
    assert (tmp_path / "eval.csv").read_text().splitlines()[1:] == ["0,0.1,1.0", "100,0.2,2.0", "200,0.5,5.0"]

    resumed.clear()  # a fresh start in the same folder leaves no event file behind
    assert not list(tmp_path.glob("events.out.tfevents.*")) and not (tmp_path / "metrics.jsonl").exists()


def test_a_video_reaches_tensorboard_as_an_animated_image(tmp_path):
    run = RunFolder(tmp_path)
    frames = np.zeros((6, 24, 32, 3), np.uint8)
    frames[:, :, :, 0] = np.arange(6)[:, None, None] * 40  # one red level per frame
    run.video("eval/video", frames, env_steps=300, fps=10)
    (img,) = _reader(tmp_path).Images("eval/video")
    gif = Image.open(io.BytesIO(img.encoded_image_string))
    assert (img.step, img.width, img.height, gif.n_frames, gif.size) == (300, 32, 24, 6, (32, 24))
    gif.seek(5)
    assert np.asarray(gif.convert("RGB"))[0, 0, 0] == 200


def test_a_sink_is_one_file_named_in_train_sinks(tmp_path, monkeypatch):
    # Outside trend_core/sinks/ a sink is named by its module path (here a namespace package's file).
    (tmp_path / "my_sinks").mkdir()
    (tmp_path / "my_sinks" / "lines.py").write_text('''
from trend_core.sinks import Sink


class Lines(Sink):
    def log(self, kind, step, wall_time, fields):
        with open(self.folder / "lines.txt", "a") as f:
            f.write(f"{kind} {step} {sorted(fields)}\\n")


SINK = Lines
''')
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = load_config(environ={}, overrides={"train": {"sinks": ["my_sinks.lines"]}})
    run = RunFolder(tmp_path / "run", cfg)
    run.log("eval", env_steps=7, success_rate=1.0, mean_return=2.0)
    assert (tmp_path / "run" / "lines.txt").read_text() == "eval 7 ['env_steps', 'mean_return', 'success_rate']\n"
    assert (tmp_path / "run" / "metrics.jsonl").exists()  # JSONL and CSV are always written
    assert not list((tmp_path / "run").glob("events.out.tfevents.*"))  # TensorBoard was not asked for
    with pytest.raises(ConfigError, match=r"train\.sinks.*unknown metrics sink 'tensorbord'"):
        load_config(environ={}, overrides={"train": {"sinks": ["tensorbord"]}})


@pytest.mark.skipif(importlib.util.find_spec("wandb") is not None,
                    reason="wandb is installed: the error for a missing extra cannot happen")
def test_the_wandb_sink_without_its_extra_says_how_to_install_it(tmp_path):
    cfg = load_config(environ={}, overrides={"train": {"sinks": ["tensorboard", "wandb"]}})  # loads anyway
    run = RunFolder(tmp_path, cfg)
    with pytest.raises(RuntimeError, match=r"pip install 'trend\[wandb\]'"):
        run.log("eval", env_steps=0, success_rate=0.0, mean_return=0.0)


def test_the_labellers_status_goes_through_the_sinks_when_it_changes(tmp_path):
    cfg = load_service_config(None, environ={})
    lab = LabellerService(cfg, tmp_path)  # no bus session until serve()
    lab.write_status()
    lab.write_status()  # nothing changed: no second record
    lab.drops.add("labeller:failed:timeout")
    lab.write_status()
    lab.metrics.close()
    records = [json.loads(line) for line in (tmp_path / "labeller" / "metrics.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in records] == ["labeller", "labeller"]
    assert records[1]["counter/labeller:failed:timeout"] == 1 and records[0]["labels"] == 0
    acc = _reader(tmp_path / "labeller")
    assert [e.value for e in acc.Scalars("labeller/counter/labeller_failed_timeout")] == [1.0]
    assert {"labeller/queries_pending", "labeller/answered"} <= set(acc.Tags()["scalars"])
    assert json.loads((tmp_path / "labeller" / "status.json").read_text())["counters"] == {
        "labeller:failed:timeout": 1}
