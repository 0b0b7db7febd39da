"""The scripted and VLM labelling backends (the human one is in human.py), behind base.LabelBackend."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from services.bus import trend_pb2 as pb
from services.bus.codec import y_to_choice
from services.labeller.base import Answer, LabelBackend
from trend_core.segments import Segment
from trend_core.teacher import ScriptedTeacher


class ScriptedBackend(LabelBackend):
    """The scripted noisy teacher. Each query's coin flips come from a generator seeded by the
    query id, so a label does not depend on arrival order or on labeller restarts."""

    name = "scripted"

    def __init__(self, cfg: Any, db_dir: Path, counters: Any):
        super().__init__(cfg, db_dir, counters)
        self.teacher_cfg = cfg.teacher

    def label(self, query_id: int, seg0: Segment, seg1: Segment) -> Answer:
        tc = self.teacher_cfg
        teacher = ScriptedTeacher(tc, np.random.default_rng([tc.seed, query_id]))
        lab = teacher.label(seg0.rewards[None].astype(np.float64), seg1.rewards[None].astype(np.float64))
        y = float(lab.y[0])
        return Answer(choice=y_to_choice(y), source="scripted", annotator=f"eps={tc.eps:g}",
                      raw=pb.PreferenceLabel.Choice.Name(y_to_choice(y)))


class VlmBackend(LabelBackend):
    """A VLM through one of the SDKs of services/labeller/vlm.py (Gemini's two, or any
    OpenAI-compatible server). Rendering happens in the labeller's loop (``prepare``); the HTTP
    work runs in worker threads (``run``)."""

    name = "vlm"
    asynchronous = True

    def __init__(self, cfg: Any, db_dir: Path, counters: Any):
        super().__init__(cfg, db_dir, counters)
        from services.labeller.vlm import BACKENDS, VlmClient, VlmImages, VlmLog, key_sources, read_api_key

        vc = cfg.labeller.vlm
        env_var, file_var = key_sources(vc)
        key = read_api_key(env_var, file_var)
        if not key:
            raise ValueError(f"vlm mode ({vc.backend}) needs an API key in ${env_var} or a file named by ${file_var}")
        self.sdk = BACKENDS[vc.backend](vc.model, key, vc.base_url, vc.timeout_s, vc.temperature)
        del key  # the key lives only inside the SDK client
        self.log = VlmLog(self.db_dir / "vlm.sqlite3")
        self.client = VlmClient(vc, self.sdk, self.log, cfg.env.task, counters)
        self.images = VlmImages(vc, cfg.env.task)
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
