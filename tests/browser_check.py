"""Open a page from disk in Debian's headless Chromium (through /usr/bin/chromedriver) and report
what a reviewer would look at: console errors, plot traces, table rows, network fetches, and a
screenshot's pixels. Used by tests/test_report_html.py and tests/test_service.py."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--window-size=1400,2400"]

PROBE = """
const q = s => document.querySelectorAll(s).length;
const plots = [...document.querySelectorAll('.js-plotly-plot')];
return {
  topview_traces: q('#topview .scatterlayer .trace'),
  timeplot_traces: q('#timeplots .scatterlayer .trace'),
  plot_divs: plots.map(p => p.id),
  data_traces: plots.map(p => (p._fullData || []).length),
  rows: Object.fromEntries(['summary', 'waypoints', 'actions', 'events', 'photos', 'limits']
                           .map(id => [id, q('table#' + id + ' tbody tr')])),
  missing: [...document.querySelectorAll('#missing li')].map(li => li.textContent),
  fetched: performance.getEntriesByType('resource').map(r => r.name).filter(n => !n.startsWith('file:') && !n.startsWith('data:')),
  hovermode: plots.length && plots[0].layout ? plots[0].layout.hovermode : null,
};
"""


def need_chromium() -> None:
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        pytest.skip("Debian's chromium and chromium-driver are not installed (.ci/run installs them: "
                    "apt-get install chromium chromium-driver)")
    pytest.importorskip("selenium")


def open_page(path: Path, screenshot: Path) -> dict:
    """The probe's answers, the browser's console messages (level, text) and the screenshot's pixels."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    profile = tempfile.mkdtemp(prefix="chromium-")
    opts = webdriver.ChromeOptions()
    for f in FLAGS + [f"--user-data-dir={profile}"]:
        opts.add_argument(f)
    opts.binary_location = CHROMIUM
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    try:
        driver.set_page_load_timeout(60)
        driver.get(Path(path).resolve().as_uri())
        # plotly draws synchronously on load; wait until both figures have their SVG
        from selenium.webdriver.support.ui import WebDriverWait
        WebDriverWait(driver, 30).until(lambda d: d.execute_script(
            "return document.readyState === 'complete' && document.querySelectorAll('.js-plotly-plot .main-svg').length > 0"))
        found = driver.execute_script(PROBE)
        found["console"] = [(e["level"], e["message"]) for e in driver.get_log("browser")]
        driver.save_screenshot(str(screenshot))
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)
    from PIL import Image
    px = np.asarray(Image.open(screenshot).convert("RGB"), dtype=np.int16)
    found["pixels"] = px
    return found


def _colour_ids(px: np.ndarray) -> np.ndarray:
    """One integer per pixel's RGB (0-255 each): a flat sort instead of np.unique's row sort."""
    rgb = px.reshape(-1, 3).astype(np.int64)
    return rgb[:, 0] << 16 | rgb[:, 1] << 8 | rgb[:, 2]


def blank_fraction(px: np.ndarray) -> float:
    """Fraction of pixels equal to the most common colour (1.0: a blank screenshot)."""
    _, counts = np.unique(_colour_ids(px), return_counts=True)
    return float(counts.max() / len(px.reshape(-1, 3)))


def distinct_colours(px: np.ndarray) -> int:
    return len(np.unique(_colour_ids(px)))
