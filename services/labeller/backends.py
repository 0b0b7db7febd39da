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

    def __init__(self, cfg: TeacherConfig):
        self.cfg = cfg

    def label(self, query_id: int, seg0: Segment, seg1: Segment) -> Answer:
        teacher = ScriptedTeacher(self.cfg, np.random.default_rng([self.cfg.seed, query_id]))
        lab = teacher.label(seg0.rewards[None].astype(np.float64), seg1.rewards[None].astype(np.float64))
        y = float(lab.y[0])
        return Answer(choice=y_to_choice(y), source="scripted", annotator=f"eps={self.cfg.eps:g}",
                      raw=pb.PreferenceLabel.Choice.Name(y_to_choice(y)))
