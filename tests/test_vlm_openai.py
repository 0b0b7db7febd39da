"""The VLM labeller's OpenAI-compatible backend through the real openai SDK, pointed at a local fake
chat-completions server (the wire format vLLM, Ollama and OpenAI share)."""

from __future__ import annotations

import base64
import logging
import time

import numpy as np
import pytest

from services.bus.codec import DropCounter
from services.config import VlmConfig, load_service_config
from services.labeller.render import png_bytes
from services.labeller.vlm import BACKENDS, VlmClient, VlmError, VlmLog, key_sources, read_api_key
from tests.fake_openai import FakeOpenAI
from tests.human_helpers import free_port

KEY = "sk-test-7c0e4a1b93"  # must never appear in a log or a database


@pytest.fixture
def fake():
    f = FakeOpenAI()
    f.base_url = f.start(free_port())
    yield f
    f.stop()


def _images():
    rng = np.random.default_rng(0)
    return png_bytes(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)), png_bytes(
        rng.integers(0, 255, (32, 32, 3), dtype=np.uint8))


def _png(url: str) -> bytes:
    prefix = "data:image/png;base64,"
    assert url.startswith(prefix), url[:40]
    return base64.b64decode(url[len(prefix):], validate=True)


def _client(tmp_path, base_url: str, **cfg):
    vc = VlmConfig(model="fake-vlm", backend="openai", base_url=base_url, prompt=cfg.pop("prompt", "single_stage"),
                   backoff_base_s=0.01, backoff_max_s=0.05, **cfg)
    sdk = BACKENDS["openai"]("fake-vlm", KEY, base_url, vc.timeout_s, vc.temperature)
    counters = DropCounter()
    log_db = VlmLog(tmp_path / "vlm.sqlite3")
    return VlmClient(vc, sdk, log_db, "drawer-open-v3", counters), counters, log_db


def test_request_carries_both_images_as_data_urls_the_prompt_and_the_key(tmp_path, fake):
    client, _, _ = _client(tmp_path, fake.base_url)
    img0, img1 = _images()
    res = client.ask(1, img0, img1)
    assert res.answer == 1 and res.raw == "1"
    req = fake.requests[-1]
    assert req["path"] == "/v1/chat/completions"
    assert req["headers"]["authorization"] == f"Bearer {KEY}"
    assert req["body"]["model"] == "fake-vlm" and req["body"]["temperature"] == 0.0
    assert [_png(u) for u in FakeOpenAI.images(req)] == [img0, img1]  # our PNGs, byte for byte, in order
    # picture 1 (sigma_0) is named before its image, picture 2 before the other
    kinds = [p["type"] if p["type"] == "image_url" else p["text"] for p in FakeOpenAI.parts(req)]
    assert kinds[1:] == ["Picture 1:", "image_url", "Picture 2:", "image_url"]
    assert "to open the drawer" in kinds[0]


@pytest.mark.parametrize("reply,answer", [("0", 0), ("1", 1), ("-1", -1), (" 1\n", 1)])
def test_answers_zero_one_minus_one_are_parsed(tmp_path, fake, reply, answer):
    client, _, _ = _client(tmp_path, fake.base_url)
    fake.plan.append(("text", reply))
    assert client.ask(1, *_images()).answer == answer


@pytest.mark.parametrize("garbage", ["Picture 2, probably.", "", "10"])
def test_garbage_is_a_counted_parse_failure_with_the_raw_answer_kept(tmp_path, fake, garbage):
    client, counters, log_db = _client(tmp_path, fake.base_url)
    fake.plan.append(("text", garbage))
    with pytest.raises(VlmError) as e:
        client.ask(7, *_images())
    assert e.value.kind == "parse" and counters.snapshot()["vlm:parse"] == 1
    rows = log_db._db.execute("SELECT response, outcome FROM vlm_requests WHERE query_id=7").fetchall()
    assert rows == [(garbage, "unparsable")]


def test_429_and_5xx_then_success_is_retried_and_each_failure_logged(tmp_path, fake):
    client, counters, log_db = _client(tmp_path, fake.base_url)
    fake.plan.extend([("status", 429), ("status", 503), ("status", 500), ("text", "0")])
    assert client.ask(2, *_images()).answer == 0
    c = counters.snapshot()
    assert c["vlm:rate_limited"] == 1 and c["vlm:server"] == 2 and c["vlm:requests_ok"] == 1
    assert len(fake.requests) == 4  # the SDK's own retries are off: every attempt is ours, and logged
    rows = log_db._db.execute("SELECT outcome, error, status, message, backend FROM vlm_requests WHERE query_id=2 "
                              "ORDER BY id").fetchall()
    assert [r[:3] for r in rows] == [("error", "rate_limited", 429), ("error", "server", 503),
                                     ("error", "server", 500), ("ok", None, 200)]
    assert all(str(r[2]) in r[3] for r in rows[:3]) and {r[4] for r in rows} == {"openai"}


def test_a_timeout_is_retried_then_fails_without_a_label(tmp_path, fake):
    client, counters, log_db = _client(tmp_path, fake.base_url, timeout_s=0.5, max_retries=1)
    fake.plan.extend([("sleep", 1.5, "1"), ("sleep", 1.5, "1")])
    with pytest.raises(VlmError) as e:
        client.ask(3, *_images())
    assert e.value.kind == "timeout" and counters.snapshot()["vlm:timeout"] == 2
    rows = log_db._db.execute("SELECT outcome, error FROM vlm_requests WHERE query_id=3").fetchall()
    assert rows == [("error", "timeout")] * 2 and not log_db._db.execute("SELECT * FROM vlm_cache").fetchall()


def test_a_dead_server_trips_the_circuit_breaker(tmp_path):
    dead = f"http://127.0.0.1:{free_port()}/v1"  # nothing listens there
    client, counters, _ = _client(tmp_path, dead, max_retries=1, breaker_failures=3, breaker_cooldown_s=60)
    kinds = []
    for q in range(4):
        with pytest.raises(VlmError) as e:
            client.ask(q, *_images())
        kinds.append(e.value.kind)
    assert kinds[0] == "server" and kinds[-1] == "circuit_open"  # a refused connection is a server failure
    assert counters.snapshot()["vlm:circuit_open"] >= 1 and client.breaker.open


def test_two_stage_sends_the_description_back_with_the_question_and_the_cache_pays_once(tmp_path, fake):
    client, counters, log_db = _client(tmp_path, fake.base_url, prompt="two_stage")
    imgs = _images()
    assert client.ask(4, *imgs).answer == 1 and len(fake.requests) == 2
    second = " ".join(FakeOpenAI.texts(fake.requests[1]))
    assert "picture 2 shows it closer" in second and "Reply with a single character" in second
    assert [_png(u) for u in FakeOpenAI.images(fake.requests[1])] == list(imgs)
    assert [r[0] for r in log_db._db.execute("SELECT stage FROM vlm_requests ORDER BY id")] == ["describe", "answer"]
    assert client.ask(5, *imgs).answer == 1 and len(fake.requests) == 2
    assert counters.snapshot()["vlm:cache_hit"] == 1


def test_the_rate_limit_spaces_requests(tmp_path, fake):
    client, _, _ = _client(tmp_path, fake.base_url, requests_per_minute=300)  # one every 0.2 s
    rng = np.random.default_rng(1)
    t0 = time.time()
    for q in range(4):  # other images each time: no cache hit
        client.ask(q, png_bytes(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)), _images()[0])
    assert time.time() - t0 >= 0.6 and len(fake.requests) == 4


def test_the_key_never_reaches_logs_or_the_database(tmp_path, fake, caplog):
    caplog.set_level(logging.DEBUG)
    client, _, log_db = _client(tmp_path, fake.base_url)
    fake.plan.extend([("status", 500), ("text", "garbage")])
    with pytest.raises(VlmError):
        client.ask(9, *_images())
    log_db.close()
    assert KEY.encode() not in (tmp_path / "vlm.sqlite3").read_bytes() and KEY not in caplog.text


def test_the_key_comes_from_openai_api_key_or_its_file(tmp_path, monkeypatch):
    vc = load_service_config(environ={"TREND_LABELLER__VLM__BACKEND": "openai"}).labeller.vlm
    env_var, file_var = key_sources(vc)
    assert (env_var, file_var) == ("OPENAI_API_KEY", "OPENAI_API_KEY_FILE")
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    (tmp_path / "key").write_text(KEY + "\n")
    monkeypatch.setenv("OPENAI_API_KEY_FILE", str(tmp_path / "key"))
    assert read_api_key(env_var, file_var) == KEY
    monkeypatch.setenv("OPENAI_API_KEY", "sk-env")
    assert read_api_key(env_var, file_var) == "sk-env"
    gem = load_service_config(environ={}).labeller.vlm
    assert key_sources(gem) == ("GEMINI_API_KEY", "GEMINI_API_KEY_FILE")
