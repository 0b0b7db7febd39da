"""The labelling app's defences over real HTTP (the app on a real uvicorn, a real SQLite store):
token guessing is throttled per address, every answer carries security headers, and the API docs
can be switched off. (tests/test_page.py proves the page still works under its policy in Chromium.)"""

from __future__ import annotations

import base64
import hashlib
import re
import time

import httpx
import pytest

from services.config import load_service_config
from services.labeller.human import build_app
from services.labeller.store import LabelStore
from tests.human_helpers import free_port
from tests.local_server import ThreadedServer
from tests.svc_helpers import wait_for

GOOD = {"Authorization": "Bearer tok-alice"}
WRONG = {"Authorization": "Bearer tok-guess"}
MAX_FAILURES, WINDOW_S = 3, 2.0


@pytest.fixture
def serve(tmp_path):
    servers, stores = [], []

    def start(**human) -> str:
        cfg = load_service_config(environ={}, overrides={"labeller": {"human": {
            "tokens": {"alice": "tok-alice"}, "auth_max_failures": MAX_FAILURES, "auth_window_s": WINDOW_S,
            **human}}})
        store = LabelStore(tmp_path / f"s{len(stores)}" / "labels.sqlite3")
        app = build_app(store, cfg)
        server = ThreadedServer(app)
        port = free_port()
        server.serve(port)
        servers.append((server, app))
        stores.append(store)
        return f"http://127.0.0.1:{port}"

    yield start
    for server, app in servers:
        server.stop()
        app.state.clips.close()


def _client(source: str) -> httpx.Client:
    """A client whose connections come from ``source`` (any 127.x address reaches the loopback server)."""
    return httpx.Client(transport=httpx.HTTPTransport(local_address=source), timeout=10)


def test_repeated_wrong_tokens_are_throttled_for_that_address_only(serve):
    url = serve()
    with _client("127.0.0.2") as guesser, _client("127.0.0.1") as annotator:
        for _ in range(MAX_FAILURES):
            assert guesser.get(url + "/api/stats", headers=WRONG).status_code == 403
        r = guesser.get(url + "/api/stats", headers=WRONG)
        assert r.status_code == 429
        wait = int(r.headers["Retry-After"])
        assert 1 <= wait <= WINDOW_S
        # While throttled, even the right token is refused: otherwise a guess's answer would still tell.
        assert guesser.get(url + "/api/stats", headers=GOOD).status_code == 429
        # Another address is untouched, and counts its own failures.
        assert annotator.get(url + "/api/stats", headers=GOOD).json()["you"] == "alice"
        assert annotator.get(url + "/api/stats", headers=WRONG).status_code == 403
        assert annotator.get(url + "/api/next", headers=GOOD).status_code == 204
        # A request without a token is no guess: a plain 401, throttled or not.
        assert guesser.get(url + "/api/stats").status_code == 401
        t0 = time.monotonic()
        wait_for(lambda: guesser.get(url + "/api/stats", headers=GOOD).status_code == 200, WINDOW_S + 5,
                 "the throttle to lift")
        assert time.monotonic() - t0 <= wait + 1


def _inline(html: str, tag: str) -> str:
    body = re.search(rf"<{tag}>(.*?)</{tag}>", html, re.DOTALL)
    assert body is not None
    return "'sha256-" + base64.b64encode(hashlib.sha256(body.group(1).encode()).digest()).decode() + "'"


def _directives(csp: str) -> dict[str, list[str]]:
    out = {}
    for part in csp.split(";"):
        name, *values = part.split()
        out[name] = values
    return out


def test_page_and_api_answers_carry_security_headers(serve):
    url = serve()
    page = httpx.get(url + "/")
    csp = _directives(page.headers["content-security-policy"])
    # Exactly the page's own inline script and style may run: nothing injected, nothing from elsewhere.
    assert csp["script-src"] == [_inline(page.text, "script")]
    assert csp["style-src"] == [_inline(page.text, "style")]
    assert csp["default-src"] == ["'none'"] and csp["frame-ancestors"] == ["'none'"]
    assert "blob:" in csp["media-src"]  # the page plays the clips it fetched with its token as blob: URLs
    answers = [page, httpx.get(url + "/api/health"), httpx.get(url + "/api/stats"),  # 200, 401
               httpx.get(url + "/api/stats", headers=WRONG),  # 403
               httpx.post(url + "/api/queries/1/label", headers=GOOD, content=b"x" * 10_000),  # 413
               httpx.get(url + "/docs")]
    assert [r.status_code for r in answers] == [200, 200, 401, 403, 413, 200]
    for r in answers:
        assert r.headers["x-frame-options"] == "DENY", r.url
        assert r.headers["x-content-type-options"] == "nosniff", r.url
        assert r.headers["referrer-policy"] == "no-referrer", r.url
        assert "frame-ancestors 'none'" in r.headers["content-security-policy"], r.url
    assert _directives(answers[1].headers["content-security-policy"])["default-src"] == ["'none'"]


@pytest.mark.parametrize("docs", [True, False])
def test_the_api_docs_can_be_switched_off(serve, docs):
    url = serve(docs=docs)
    codes = [httpx.get(url + p).status_code for p in ("/docs", "/redoc", "/openapi.json")]
    assert codes == ([200] * 3 if docs else [404] * 3)
    if docs:  # the throttle's answer is documented where a token is asked for, and only there
        paths = httpx.get(url + "/openapi.json").json()["paths"]
        assert "429" in paths["/api/stats"]["get"]["responses"] and "429" in paths["/api/next"]["get"]["responses"]
        assert "429" not in paths["/api/health"]["get"]["responses"]
    assert httpx.get(url + "/api/stats", headers=GOOD).status_code == 200  # the API itself stays
