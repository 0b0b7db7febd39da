"""Labelling backends: given a decoded query, produce a label. ``scripted`` lives here; the VLM and
human modes plug in behind the same interface."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.bus import trend_pb2 as pb
from services.bus.codec import y_to_choice
from trend_core.config import TeacherConfig
from trend_core.segments import Segment
from trend_core.teacher import ScriptedTeacher


@dataclass
class Answer:
    choice: int  # PreferenceLabel.Choice
    source: str
    annotator: str = ""
    raw: str = ""


class ScriptedBackend:
    """The scripted noisy teacher. Each query's coin flips come from a generator seeded by the
    query id, so a label does not depend on arrival order or on labeller restarts."""

    name = "scripted"
    asynchronous = False

    def __init__(self, cfg: TeacherConfig):
        self.cfg = cfg

    def label(self, query_id: int, seg0: Segment, seg1: Segment) -> Answer:
        teacher = ScriptedTeacher(self.cfg, np.random.default_rng([self.cfg.seed, query_id]))
        lab = teacher.label(seg0.rewards[None].astype(np.float64), seg1.rewards[None].astype(np.float64))
        y = float(lab.y[0])
        return Answer(choice=y_to_choice(y), source="scripted", annotator=f"eps={self.cfg.eps:g}",
                      raw=pb.PreferenceLabel.Choice.Name(y_to_choice(y)))


class VlmBackend:
    """Gemini through one of the two SDKs (services/labeller/vlm.py). Rendering happens in the
    labeller's loop (``prepare``); the HTTP work runs in worker threads (``run``)."""

    name = "vlm"
    asynchronous = True

    def __init__(self, cfg, task: str, log_path, counters):
        from services.labeller.vlm import BACKENDS, VlmClient, VlmImages, VlmLog, read_api_key

        vc = cfg.labeller.vlm
        key = read_api_key(vc.api_key_env)
        if not key:
            raise ValueError(f"vlm mode needs an API key in ${vc.api_key_env} or a file named by $GEMINI_API_KEY_FILE")
        self.sdk = BACKENDS[vc.backend](vc.model, key, vc.base_url, vc.timeout_s, vc.temperature)
        del key  # the key lives only inside the SDK client
        self.log = VlmLog(log_path)
        self.client = VlmClient(vc, self.sdk, self.log, task, counters)
        self.images = VlmImages(vc, task)
        self.source = f"vlm:{vc.model}"
        self.max_concurrency = vc.max_concurrency
        self.retry_failed_after_s = vc.retry_failed_after_s
        self.max_attempts = vc.max_attempts_per_query

    def prepare(self, query_id: int, seg0: Segment, seg1: Segment) -> tuple[int, bytes, bytes]:
        return query_id, self.images.image(seg0), self.images.image(seg1)

    def run(self, job: tuple[int, bytes, bytes]) -> Answer:
        qid, img0, img1 = job
        res = self.client.ask(qid, img0, img1)
        choice = {0: pb.PreferenceLabel.FIRST, 1: pb.PreferenceLabel.SECOND,
                  -1: pb.PreferenceLabel.NO_PREFERENCE}[res.answer]
        return Answer(choice=choice, source=self.source, annotator=self.sdk.name, raw=res.raw)

    def close(self) -> None:
        self.images.renderer.close()
        self.log.close()
