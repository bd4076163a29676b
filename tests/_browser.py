"""Headless Debian Chromium for the browser tests (through chromedriver and selenium)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
SKIP_BROWSER = os.environ.get("COAEGIS_SKIP_BROWSER", "").strip()  # any value: the reason to skip


def start_browser():
    """Headless Debian Chromium through chromedriver, or a clear reason why not."""
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not Path(p).exists()]
    if missing:
        raise RuntimeError(f"{' and '.join(missing)} not found: install Debian's packages with "
                           "`apt-get install -y chromium chromium-driver` (or set COAEGIS_SKIP_BROWSER=<why> to skip "
                           "the browser tests)")
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError as exc:
        raise RuntimeError(f"selenium is not installed ({exc}): pip install -e '.[dev]'") from exc
    profile = tempfile.mkdtemp(prefix="coaegis-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", "--window-size=1400,1000", f"--user-data-dir={profile}"):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(30)
    driver.set_script_timeout(10)
    return driver, profile


def network_urls(driver) -> list[str]:
    """Every request URL in the browser's DevTools performance log."""
    urls = []
    for entry in driver.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        if msg.get("method") == "Network.requestWillBeSent":
            urls.append(msg["params"]["request"]["url"])
        elif msg.get("method") == "Network.webSocketCreated":
            urls.append(msg["params"]["url"])
    return urls
