"""Screenshot of TensorBoard's scalars for a run folder (docs/tensorboard-scalars.png), with headless
Chromium against a real `tensorboard --logdir`. Needs Debian's chromium and chromium-driver.

    .venv/bin/python scripts/tensorboard_screenshot.py RUN_PARENT_DIR docs/tensorboard-scalars.png
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("logdir")
    p.add_argument("out")
    p.add_argument("--tags", help="tag regex of the charts shown",
                   default="^(eval/.*|train/episode_return|reward/(clean_ratio|reward_true_pair_acc|reward_acc))$")
    p.add_argument("--size", default="1400,1450")
    p.add_argument("--wait", type=float, default=12.0, help="seconds for the charts to draw")
    args = p.parse_args()
    port = _free_port()
    tb = subprocess.Popen([str(Path(sys.executable).with_name("tensorboard")), "--logdir", args.logdir,
                           "--host", "127.0.0.1", "--port", str(port)],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    profile = tempfile.mkdtemp(prefix="tb-chromium-")
    try:
        url = f"http://127.0.0.1:{port}"
        for _ in range(120):  # TensorBoard answers once it has loaded the event files
            try:
                urllib.request.urlopen(url, timeout=1).close()
                break
            except OSError:
                time.sleep(0.5)
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        opts = webdriver.ChromeOptions()
        opts.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
        for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                     "--disable-component-update", "--disable-sync", "--no-first-run",
                     f"--user-data-dir={profile}", f"--window-size={args.size}"):
            opts.add_argument(flag)
        driver = webdriver.Chrome(service=Service(shutil.which("chromedriver") or "/usr/bin/chromedriver"),
                                  options=opts)
        try:
            from selenium.webdriver.common.by import By
            from selenium.webdriver.common.keys import Keys

            driver.get(f"{url}/#timeseries")
            time.sleep(args.wait)
            # Raw values with every point in scale (the settings pane is open on a first visit).
            for box in driver.find_elements(By.CSS_SELECTOR, "input[type='number']")[:1]:  # smoothing
                box.send_keys(Keys.CONTROL, "a")
                box.send_keys("0", Keys.TAB)
            outliers = "//*[normalize-space(text())='Ignore outliers in chart scaling']"
            for label in driver.find_elements(By.XPATH, outliers):
                label.click()
            for button in driver.find_elements(By.CSS_SELECTOR, "button[aria-label='Close side pane']"):
                button.click()  # the settings pane would hide a column of charts
            box = driver.find_element(By.CSS_SELECTOR, "input[placeholder='Filter tags (regex)']")
            box.send_keys(args.tags)
            box.send_keys(Keys.ESCAPE)  # close the tag suggestions over the charts
            time.sleep(args.wait)
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            driver.save_screenshot(args.out)
        finally:
            driver.quit()
    finally:
        tb.terminate()
        tb.wait(timeout=20)
        shutil.rmtree(profile, ignore_errors=True)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
