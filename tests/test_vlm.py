"""The VLM labeller through both real Gemini SDKs, pointed at a local fake Gemini REST server."""

from __future__ import annotations

import base64
import logging
import socket

import numpy as np
import pytest

from services.bus.codec import DropCounter
from services.config import VlmConfig, load_service_config
from services.labeller.render import png_bytes
from services.labeller.vlm import BACKENDS, VlmClient, VlmError, VlmLog, parse_answer
from tests.fake_gemini import FakeGemini

KEY = "test-key-5b1f0c2e9d"  # must never appear in a log or a database


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def fake():
    f = FakeGemini()
    f.base_url = f.start(_port())
    yield f
    f.stop()


def _b64(data: str) -> bytes:
    """Either SDK's base64 (standard or URL-safe, padded or not)."""
    data = data.replace("-", "+").replace("_", "/")
    return base64.b64decode(data + "=" * (-len(data) % 4))


def _images():
    rng = np.random.default_rng(0)
    return png_bytes(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)), png_bytes(
        rng.integers(0, 255, (32, 32, 3), dtype=np.uint8))


def _client(tmp_path, backend: str, base_url: str, **cfg):
    vc = VlmConfig(model="fake-model", backend=backend, base_url=base_url, prompt=cfg.pop("prompt", "single_stage"),
                   backoff_base_s=0.01, backoff_max_s=0.05, **cfg)
    sdk = BACKENDS[backend]("fake-model", KEY, base_url, vc.timeout_s, vc.temperature)
    counters = DropCounter()
    log_db = VlmLog(tmp_path / "vlm.sqlite3")
    return VlmClient(vc, sdk, log_db, "drawer-open-v3", counters), counters, log_db


BOTH = ["google-genai", "google-generativeai"]


@pytest.mark.parametrize("backend", BOTH)
def test_request_carries_both_images_the_prompt_and_the_key_header(tmp_path, fake, backend):
    client, _, _ = _client(tmp_path, backend, fake.base_url)
    img0, img1 = _images()
    res = client.ask(1, img0, img1)
    assert res.answer == 1 and res.raw.strip() == "1"
    req = fake.requests[-1]
    assert req["model_action"] == "fake-model:generateContent"
    assert req["headers"]["x-goog-api-key"] == KEY
    parts = fake.parts(req)
    images = [_b64(p["inline_data"]["data"] if "inline_data" in p else p["inlineData"]["data"])
              for p in parts if "inline_data" in p or "inlineData" in p]
    assert images == [img0, img1]  # our PNGs, byte for byte, in order
    text = " ".join(p.get("text", "") for p in parts)
    assert "to open the drawer" in text and "Picture 1" in text and "Picture 2" in text


@pytest.mark.parametrize("backend", BOTH)
@pytest.mark.parametrize("reply,answer", [("0", 0), ("1", 1), ("-1", -1), (" 1\n", 1)])
def test_answers_zero_one_minus_one_are_parsed(tmp_path, fake, backend, reply, answer):
    client, _, _ = _client(tmp_path, backend, fake.base_url)
    fake.plan.append(("text", reply))
    assert client.ask(1, *_images()).answer == answer


@pytest.mark.parametrize("backend", BOTH)
def test_garbage_is_a_counted_parse_failure_with_the_raw_answer_kept(tmp_path, fake, backend):
    client, counters, log_db = _client(tmp_path, backend, fake.base_url)
    fake.plan.append(("text", "Picture 2, probably."))
    with pytest.raises(VlmError) as e:
        client.ask(7, *_images())
    assert e.value.kind == "parse"
    assert counters.snapshot()["vlm:parse"] == 1
    rows = log_db._db.execute("SELECT response FROM vlm_requests WHERE query_id=7").fetchall()
    assert rows == [("Picture 2, probably.",)]


@pytest.mark.parametrize("backend", BOTH)
def test_429_then_success_is_retried(tmp_path, fake, backend):
    client, counters, log_db = _client(tmp_path, backend, fake.base_url)
    fake.plan.extend([("status", 429), ("status", 503), ("text", "0")])
    assert client.ask(2, *_images()).answer == 0
    c = counters.snapshot()
    assert c["vlm:rate_limited"] == 1 and c["vlm:server"] == 1 and c["vlm:requests_ok"] == 1
    assert len(fake.requests) == 3
    # each failed attempt keeps its HTTP status and the SDK's own message in the audit log
    rows = log_db._db.execute("SELECT outcome, error, status, message FROM vlm_requests WHERE query_id=2 "
                              "ORDER BY id").fetchall()
    assert [r[:3] for r in rows] == [("error", "rate_limited", 429), ("error", "server", 503), ("ok", None, 200)]
    assert all(str(r[2]) in r[3] for r in rows[:2]), rows


@pytest.mark.parametrize("backend", BOTH)
def test_a_timeout_is_retried_then_fails_without_a_label(tmp_path, fake, backend):
    client, counters, _ = _client(tmp_path, backend, fake.base_url, timeout_s=0.5, max_retries=1)
    fake.plan.extend([("sleep", 1.5, "1"), ("sleep", 1.5, "1")])
    with pytest.raises(VlmError) as e:
        client.ask(3, *_images())
    assert e.value.kind == "timeout"
    assert counters.snapshot()["vlm:timeout"] == 2


@pytest.mark.parametrize("backend", BOTH)
def test_a_dead_server_trips_the_circuit_breaker(tmp_path, backend):
    dead = f"http://127.0.0.1:{_port()}"  # nothing listens there
    client, counters, _ = _client(tmp_path, backend, dead, max_retries=1, breaker_failures=3, breaker_cooldown_s=60)
    kinds = []
    for q in range(4):
        with pytest.raises(VlmError) as e:
            client.ask(q, *_images())
        kinds.append(e.value.kind)
    assert kinds[-1] == "circuit_open"
    assert counters.snapshot()["vlm:circuit_open"] >= 1
    assert client.breaker.open


@pytest.mark.parametrize("backend", BOTH)
def test_two_stage_prompt_sends_the_description_back_with_the_question(tmp_path, fake, backend):
    client, _, log_db = _client(tmp_path, backend, fake.base_url, prompt="two_stage")
    assert client.ask(4, *_images()).answer == 1
    assert len(fake.requests) == 2
    second = " ".join(p.get("text", "") for p in fake.parts(fake.requests[1]))
    assert "picture 2 shows it closer" in second and "Reply with a single character" in second
    stages = [r[0] for r in log_db._db.execute("SELECT stage FROM vlm_requests ORDER BY id")]
    assert stages == ["describe", "answer"]


def test_the_cache_avoids_paying_twice(tmp_path, fake):
    client, counters, _ = _client(tmp_path, "google-genai", fake.base_url)
    imgs = _images()
    client.ask(5, *imgs)
    client.ask(6, *imgs)
    assert len(fake.requests) == 1 and counters.snapshot()["vlm:cache_hit"] == 1


def test_the_key_never_reaches_logs_or_the_database(tmp_path, fake, caplog):
    caplog.set_level(logging.DEBUG)
    for backend in BOTH:
        (tmp_path / backend).mkdir()
        client, _, log_db = _client(tmp_path / backend, backend, fake.base_url)
        fake.plan.extend([("status", 500), ("text", "garbage")])
        with pytest.raises(VlmError):
            client.ask(9, *_images())
        log_db.close()
        assert KEY.encode() not in (tmp_path / backend / "vlm.sqlite3").read_bytes()
    assert KEY not in caplog.text


def test_parse_is_strict():
    for bad in ("", "2", "yes", "0 or 1", "-", "01"):
        with pytest.raises(VlmError):
            parse_answer(bad)


def test_vlm_mode_requires_a_model_name(tmp_path):
    from trend_core.config import ConfigError

    with pytest.raises(ConfigError, match="labeller.vlm.model"):
        load_service_config(environ={"TREND_LABELLER__MODE": "vlm"})
