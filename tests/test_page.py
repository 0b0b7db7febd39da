"""The labelling page in a real browser: headless Debian Chromium driven by chromedriver (selenium)."""

from __future__ import annotations

import base64
import os
import shutil
import time
from pathlib import Path

import httpx
import pytest

from services.bus import trend_pb2 as pb
from tests.human_helpers import FakeLearner, HumanLabeller, ReferenceClips, segments
from tests.svc_helpers import wait_for

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def _browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--autoplay-policy=no-user-gesture-required", "--window-size=1200,800"):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(shutil.which("chromedriver") or "/usr/bin/chromedriver"), options=opts)


def test_page_plays_both_clips_and_a_key_press_labels_the_query_over_zenoh(tmp_path):
    if not shutil.which("chromium") or not shutil.which("chromedriver"):
        pytest.fail("Debian's chromium and chromium-driver are required (scripts/bootstrap.sh installs them)")
    lab = HumanLabeller(tmp_path, lease_s=3.0)  # short: the page must renew it to keep the pair
    lab.start()
    learner = FakeLearner(lab.endpoint)
    driver = None
    try:
        learner.wait_connected()
        s = segments(2, h=30)
        learner.ask(7, s[0], s[1])
        wait_for(lambda: httpx.get(lab.url + "/api/health").json()["queries_pending"] == 1, 30, "the query")
        driver = _browser()
        driver.get(lab.url + "/?token=tok-alice")

        def playing():
            return driver.execute_script(
                "const v=[...document.querySelectorAll('video')];"
                "return v.length===2 && v.every(x => x.readyState >= 2 && x.currentTime > 0 && x.videoWidth > 0);")

        wait_for(playing, 60, "both clips playing")
        assert "push the red button" in driver.find_element("id", "instruction").text
        driver.save_screenshot(str(tmp_path / "page.png"))
        assert (tmp_path / "page.png").stat().st_size > 20_000
        if os.environ.get("TREND_UPDATE_SCREENSHOT"):  # refresh the README's screenshot on request
            shutil.copy(tmp_path / "page.png", ROOT / "docs" / "labelling-page.png")
        # which segment the page plays on the right, byte for byte against the test's own rendering
        b64 = driver.execute_async_script(
            "const done = arguments[arguments.length - 1];"
            "fetch(document.getElementById('right').src).then(r => r.arrayBuffer()).then(b => {"
            "  const u = new Uint8Array(b); let s = '';"
            "  for (const c of u) s += String.fromCharCode(c); done(btoa(s)); });")
        ref = ReferenceClips(tmp_path / "ref")
        on_right = ref.which(learner.asked[7], base64.b64decode(b64))
        ref.close()
        # the page renews its lease while the clips are open: after twice the lease, bob still cannot have it
        time.sleep(7.0)
        assert httpx.get(lab.url + "/api/next", headers={"Authorization": "Bearer tok-bob"}).status_code == 204
        from selenium.webdriver.common.keys import Keys

        driver.find_element("tag name", "body").send_keys(Keys.ARROW_RIGHT)
        wait_for(lambda: 7 in learner.labels, 30, "the label at the learner over Zenoh")
        m = learner.labels[7]
        assert m.source == "human" and m.annotator == "alice" and m.raw == "right"
        # the annotator preferred the right clip: the learner gets that segment as the preferred one
        assert m.choice == (pb.PreferenceLabel.FIRST if on_right == 0 else pb.PreferenceLabel.SECOND)
        assert "Not saved" not in driver.find_element("id", "message").text
        time.sleep(0.5)
        assert "Nothing to label" in driver.find_element("id", "instruction").text
    finally:
        if driver is not None:
            driver.quit()
        learner.close()
        lab.stop()
