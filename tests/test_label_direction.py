"""Which segment a label prefers, pinned end to end for the scripted and VLM labellers: a labeller
process, a real Zenoh session on the learner's side, and (VLM) a fake Gemini or a fake
OpenAI-compatible server at the wire. The human
mode's left/right is pinned byte for byte in test_human.py and test_page.py."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from services.bus import trend_pb2 as pb
from services.bus.codec import decode_segment, label_to_y
from services.config import VlmConfig
from services.labeller.vlm import VlmImages
from tests.fake_gemini import FakeGemini
from tests.fake_openai import FakeOpenAI
from tests.human_helpers import FakeLearner, LabellerProcess, free_port, segments, true_returns
from tests.svc_helpers import wait_for
from trend_core.teacher import rational_label

pytestmark = pytest.mark.slow


def _b64(data: str) -> bytes:
    """The SDK's base64 (standard or URL-safe, padded or not)."""
    data = data.replace("-", "+").replace("_", "/")
    return base64.b64decode(data + "=" * (-len(data) % 4))


def _ready(tmp_path, env):
    lab = LabellerProcess(tmp_path, env)
    lab.start()
    learner = FakeLearner(lab.endpoint)
    learner.wait_connected()
    return lab, learner


def test_scripted_at_eps_0_prefers_the_larger_true_return(tmp_path):
    lab, learner = _ready(tmp_path, {"TREND_TEACHER__EPS": "0"})
    try:
        segs = segments(12, seed=1)
        for i in range(6):  # the same pairs both ways round: each direction is asked
            a, b = (segs[2 * i], segs[2 * i + 1]) if i % 2 else (segs[2 * i + 1], segs[2 * i])
            learner.ask(200 + i, a, b)
        wait_for(lambda: len(learner.labels) == 6, 60, "six labels over Zenoh")
    finally:
        learner.close()
        lab.stop()
    seen = set()
    for qid, m in learner.labels.items():
        r0, r1 = true_returns(learner.asked[qid])
        assert r0 != r1
        want = pb.PreferenceLabel.SECOND if r1 > r0 else pb.PreferenceLabel.FIRST
        assert m.choice == want, (qid, r0, r1, m.choice)
        # and in the learner's terms: y = 1 means sigma_1 preferred, as the trainer's truth says
        assert label_to_y(m) == float(rational_label(np.array([r0]), np.array([r1]))[0])
        seen.add(m.choice)
    assert seen == {pb.PreferenceLabel.FIRST, pb.PreferenceLabel.SECOND}


def _sent_images(req: dict, backend: str) -> list[bytes]:
    if backend == "openai":
        return [_b64(u.removeprefix("data:image/png;base64,")) for u in FakeOpenAI.images(req)]
    return [_b64((p.get("inline_data") or p["inlineData"])["data"])
            for p in FakeGemini.parts(req) if "inline_data" in p or "inlineData" in p]


@pytest.mark.parametrize("backend", ["google-genai", "openai"])
def test_vlm_answer_0_is_the_first_segment_and_1_the_second_at_the_learner(tmp_path, backend):
    fake = FakeOpenAI(answer="0") if backend == "openai" else FakeGemini(answer="0")
    base = fake.start(free_port())
    env = {"TREND_LABELLER__MODE": "vlm", "TREND_LABELLER__VLM__MODEL": "fake-model",
           "TREND_LABELLER__VLM__BACKEND": backend, "TREND_LABELLER__VLM__BASE_URL": json.dumps(base),
           "GEMINI_API_KEY": "k-1", "OPENAI_API_KEY": "k-1",
           "TREND_LABELLER__VLM__RENDER_SIZE": "96", "TREND_LABELLER__VLM__IMAGE_SIZE": "64"}
    lab, learner = _ready(tmp_path, env)
    try:
        segs = segments(4, seed=2)
        learner.ask(300, segs[0], segs[1])
        wait_for(lambda: 300 in learner.labels, 60, "the label for answer 0")
        n0 = len(fake.requests)
        fake.answer = "1"
        learner.ask(301, segs[2], segs[3])  # other images: not answered from the cache
        wait_for(lambda: 301 in learner.labels, 60, "the label for answer 1")
    finally:
        learner.close()
        lab.stop()
        fake.stop()
    assert learner.labels[300].choice == pb.PreferenceLabel.FIRST and label_to_y(learner.labels[300]) == 0.0
    assert learner.labels[301].choice == pb.PreferenceLabel.SECOND and label_to_y(learner.labels[301]) == 1.0
    # "Picture 1" is sigma_0: the images the fake was shown, byte for byte against this process's rendering
    images = VlmImages(VlmConfig(model="fake-model", render_size=96, image_size=64), "button-press-v3")
    for req, qid in ((fake.requests[n0 - 1], 300), (fake.requests[-1], 301)):
        sent = _sent_images(req, backend)
        q = learner.asked[qid]
        want = [images.image(decode_segment(s, "h")) for s in (q.seg0, q.seg1)]
        assert want[0] != want[1] and sent == want
    images.renderer.close()
