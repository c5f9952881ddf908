"""The QA dashboard in a real browser: headless Chromium driven by Selenium through the system
chromedriver (never selenium-manager), over http://127.0.0.1 (as `make serve`) and file://.

Needs the Debian packages chromium and chromium-driver and the PyPI package selenium; skipped
with a reason when they are absent.
"""

from __future__ import annotations

import functools
import http.server
import os
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.dashboard.html import BLEND_LABEL, MISSING
from tests.test_dashboard import (
    CHANGED,
    HELD,
    UNCERTAIN,
    WITH_MEDIA,
    build_blendshape_site,
    build_published_site,
)

CHROMIUM = next((p for p in ("/usr/lib/chromium/chromium", shutil.which("chromium") or "",
                             shutil.which("chromium-browser") or "") if p and Path(p).is_file()),
                None)
CHROMEDRIVER = Path("/usr/bin/chromedriver")

pytestmark = pytest.mark.skipif(
    CHROMIUM is None or not CHROMEDRIVER.is_file(),
    reason="needs Chromium and chromedriver (apt-get install -y chromium chromium-driver)",
)
webdriver = pytest.importorskip("selenium.webdriver", reason="needs selenium (pip install selenium)")
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

# Expected order of the tortoise takes by std (known from the fixture's amplitudes: S0001 and
# S0006 are equal, so they keep their table order both ways; S0004 is the outlier).
ASCENDING = ["S0005", "S0001", "S0006", "S0002", "S0003", "S0004"]
DESCENDING = ["S0004", "S0003", "S0002", "S0001", "S0006", "S0005"]


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):
        pass


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory) -> Path:
    return build_published_site(tmp_path_factory.mktemp("browser"))


@pytest.fixture(scope="module")
def base_url(out_dir):
    handler = functools.partial(_QuietHandler, directory=str(out_dir))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()
    thread.join(timeout=10)


@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    os.environ["SE_OFFLINE"] = "true"  # never let selenium-manager look for a driver online
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--window-size=1200,900",
                 "--autoplay-policy=no-user-gesture-required", "--mute-audio",
                 f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=options)
    drv.set_page_load_timeout(30)
    yield drv
    drv.quit()


def _load(driver, url: str) -> None:
    driver.get(url)
    WebDriverWait(driver, 15).until(
        lambda d: d.execute_script("return document.readyState") == "complete")


def _console_errors(driver) -> list[dict]:
    return [e for e in driver.get_log("browser") if e.get("level") in ("SEVERE", "ERROR")]


def _foreign_requests(driver, base: str) -> list[str]:
    names = driver.execute_script(
        "return performance.getEntriesByType('resource').map(e => e.name)"
        ".concat([location.href])")
    return [n for n in names if not n.startswith(base)]


def _std_order(driver, character: str) -> tuple[list[str], list[float]]:
    rows = driver.find_elements(By.CSS_SELECTOR, f"#char-{character} table.takes tbody tr")
    sentences = [r.find_element(By.CSS_SELECTOR, "td a").text for r in rows]
    headers = [th.text.strip(" ▲▼") for th in driver.find_elements(
        By.CSS_SELECTOR, f"#char-{character} table.takes thead th")]
    col = headers.index("mouth std") + 1
    values = [float(r.find_element(By.CSS_SELECTOR, f"td:nth-child({col})")
                    .get_attribute("data-value")) for r in rows]
    return sentences, values


def _click_std(driver, character: str) -> str:
    th = next(th for th in driver.find_elements(
        By.CSS_SELECTOR, f"#char-{character} table.takes thead th[data-sort]")
        if th.text.strip(" ▲▼") == "mouth std")
    th.find_element(By.TAG_NAME, "button").click()
    return th.get_attribute("aria-sort")


def _check_dashboard(driver, index_url: str, base: str, out_dir: Path, shot: Path) -> None:
    _load(driver, index_url)
    assert driver.title == "QA dashboard"
    # Take tables and plots.
    tables = driver.find_elements(By.CSS_SELECTOR, "section.character table.takes")
    assert len(tables) == 2
    assert len(driver.find_elements(By.CSS_SELECTOR, "section.character svg.box-strip")) == 2
    assert len(driver.find_elements(By.CSS_SELECTOR, "section.character svg.trend")) == 2
    assert len(driver.find_elements(By.CSS_SELECTOR, "table.takes svg.sparkline")) == 12
    box = driver.find_element(By.CSS_SELECTOR, "#char-tortoise svg.box-strip")
    assert box.size["width"] > 300 and box.size["height"] > 50  # laid out, not collapsed
    driver.save_screenshot(str(shot))  # before any click scrolls the page
    # Without a click the table is in sentence order; clicking the std header sorts it.
    sentences, _ = _std_order(driver, "tortoise")
    assert sentences == sorted(sentences)
    assert _click_std(driver, "tortoise") == "ascending"
    sentences, values = _std_order(driver, "tortoise")
    assert sentences == ASCENDING and values == sorted(values)
    assert _click_std(driver, "tortoise") == "descending"
    sentences, values = _std_order(driver, "tortoise")
    assert sentences == DESCENDING and values == sorted(values, reverse=True)
    # The other character's table is left alone.
    assert _std_order(driver, "serpent")[0] == sorted(_std_order(driver, "serpent")[0])

    assert _console_errors(driver) == []
    assert _foreign_requests(driver, base) == []

    # Follow a link to the take with renders and audio.
    sentence, character = WITH_MEDIA
    link = driver.find_element(By.CSS_SELECTOR, f"#char-{character} table.takes tbody a"
                                                f"[href='takes/{character}_{sentence}.html']")
    link.click()
    WebDriverWait(driver, 15).until(
        lambda d: d.current_url.endswith(f"takes/{character}_{sentence}.html")
        and d.execute_script("return document.readyState") == "complete")
    assert driver.find_element(By.TAG_NAME, "h1").text == f"{sentence} on {character}"
    series = driver.find_elements(By.CSS_SELECTOR, "svg.displacement g.series")
    assert len(series) == 5
    assert len(driver.find_elements(By.CSS_SELECTOR, "table.displacement-table tbody tr")) == 5
    # The relative links into the output folder load: images decode, the WAV has its length.
    WebDriverWait(driver, 15).until(lambda d: d.execute_script(
        "const a = document.querySelector('audio'); return a.readyState >= 1 && "
        "isFinite(a.duration)"))
    duration = driver.execute_script("return document.querySelector('audio').duration")
    assert duration == pytest.approx(1.0, abs=0.01)
    widths = driver.execute_script(
        "return [document.querySelector('img.contact-sheet').naturalWidth,"
        " document.querySelector('img.frame').naturalWidth]")
    assert widths == [120, 80]          # the preview: 3 frames of 40 px in rows of 2
    window = driver.find_element(By.CSS_SELECTOR, ".frame-player .sprite")
    assert window.size == {"width": 42, "height": 42}   # one 40 px frame and its border
    # The player's button plays the audio and the frames follow it to the last one (3 frames
    # at 30 fps): the third tile, first column of the second row. Playing, not seeking:
    # python's http.server answers no Range requests.
    driver.find_element(By.CSS_SELECTOR, ".frame-player button.play").click()
    WebDriverWait(driver, 10).until(lambda d: d.execute_script(
        "return document.querySelector('img.frame').dataset.shown") == "2")
    assert driver.execute_script("const s = document.querySelector('img.frame').style; "
                                 "return [s.left, s.top]") == ["0px", "-40px"]
    # The findings and the trend across runs, drawn from data/<character>.js by dashboard.js.
    assert driver.find_elements(By.CSS_SELECTOR, "#take-findings .live") == []
    assert driver.find_element(By.CSS_SELECTOR, "#take-findings p").text == "No findings in run run-2."
    assert len(driver.find_elements(By.CSS_SELECTOR, "#trend svg.trend g.series circle")) == 2
    assert [r.text.split()[0] for r in driver.find_elements(
        By.CSS_SELECTOR, "#trend table.runs tbody tr")] == ["run-1", "run-2"]
    assert _console_errors(driver) == []
    assert _foreign_requests(driver, base) == []
    # A take with a finding shows it, and its std going up is drawn going up.
    _load(driver, index_url.replace("index.html", f"takes/{CHANGED[1]}_{CHANGED[0]}.html"))
    badge = driver.find_element(By.CSS_SELECTOR, "#take-findings li .badge")
    assert badge.text == "regression" and "error" in badge.get_attribute("class")
    ys = [float(c.get_attribute("cy")) for c in driver.find_elements(
        By.CSS_SELECTOR, "#trend svg.trend g.series circle")]
    assert len(ys) == 2 and ys[1] < ys[0]
    box = driver.find_element(By.CSS_SELECTOR, "#trend svg.trend")
    assert box.size["width"] > 300 and box.size["height"] > 100
    assert _console_errors(driver) == []
    # Back to the dashboard through the page's own link.
    driver.find_element(By.LINK_TEXT, "← dashboard").click()
    WebDriverWait(driver, 15).until(lambda d: d.current_url.endswith("qa/index.html"))


def _assert_not_blank(path: Path) -> None:
    with Image.open(path) as image:
        pixels = np.asarray(image.convert("RGB"))
    assert pixels.shape[0] > 100 and pixels.shape[1] > 100
    flat = pixels.reshape(-1, 3)
    colours, counts = np.unique(flat, axis=0, return_counts=True)
    assert len(colours) > 10
    background_share = counts.max() / counts.sum()
    assert background_share < 0.95, f"{background_share:.1%} of the screenshot is one colour"
    # The page's header band (#20344c) is where the stylesheet puts it.
    assert pixels[5, 5].tolist() == [0x20, 0x34, 0x4C]


def test_dashboard_over_http(driver, base_url, out_dir, tmp_path):
    shot = tmp_path / "dashboard_http.png"
    _check_dashboard(driver, f"{base_url}/qa/index.html", base_url, out_dir, shot)
    _assert_not_blank(shot)


def test_dashboard_from_file_url(driver, out_dir, tmp_path):
    base = out_dir.resolve().as_uri()
    shot = tmp_path / "dashboard_file.png"
    _check_dashboard(driver, f"{base}/qa/index.html", base, out_dir, shot)
    _assert_not_blank(shot)


def test_uncertain_and_waiting_takes_are_visible(driver, base_url, tmp_path):
    """The take whose offset is not trusted is marked in its row and on its page (banner and the
    finding drawn by dashboard.js); the take held for a manual offset is listed near the top with
    its candidate offsets."""
    _load(driver, f"{base_url}/qa/index.html")
    waiting = driver.find_element(By.ID, "waiting")
    assert waiting.is_displayed() and waiting.size["height"] > 50
    summary = driver.find_element(By.ID, "summary")
    assert waiting.location["y"] > summary.location["y"]                   # right below the summary
    assert waiting.location["y"] < driver.find_element(By.ID, "checks").location["y"]
    row = waiting.find_element(By.CSS_SELECTOR, "table.waiting tbody tr")
    assert row.find_element(By.CSS_SELECTOR, "td").text == HELD["take"]
    shown = [c.text for c in row.find_elements(By.CSS_SELECTOR, ".candidate")]
    assert shown == [f"{o:+.1f}" for o, _ in HELD["candidates"]]
    assert driver.find_element(By.ID, "n-waiting").text == "1"
    sentence, character = UNCERTAIN
    mark = driver.find_element(By.CSS_SELECTOR, f"#char-{character} table.takes .sync-uncertain")
    assert mark.is_displayed() and "uncertain" in mark.text and "threshold 0.5" in mark.get_attribute("title")
    badge_row = mark.find_element(By.XPATH, "./ancestor::tr")
    assert "sync_uncertain" in badge_row.text and "flagged" in badge_row.get_attribute("class")
    colour = driver.execute_script("return getComputedStyle(arguments[0]).color", mark)
    assert colour == "rgb(138, 59, 0)"                                     # the stylesheet's, not the body's
    driver.execute_script("arguments[0].scrollIntoView()", waiting)
    driver.save_screenshot(str(tmp_path / "waiting.png"))
    assert _console_errors(driver) == []
    _load(driver, f"{base_url}/qa/takes/{character}_{sentence}.html")
    banner = driver.find_element(By.ID, "sync-uncertain")
    assert banner.is_displayed() and "Sync uncertain" in banner.text
    WebDriverWait(driver, 10).until(lambda d: d.find_elements(By.CSS_SELECTOR, "#take-findings li .badge"))
    badges = [b.text for b in driver.find_elements(By.CSS_SELECTOR, "#take-findings li .badge")]
    assert badges == ["sync_uncertain"]
    driver.save_screenshot(str(tmp_path / "uncertain_take.png"))
    assert _console_errors(driver) == []


def _column(driver, character: str, header: str) -> list[str]:
    """The text of one column of a character's takes table, in the order shown."""
    headers = [th.text.strip(" ▲▼") for th in driver.find_elements(
        By.CSS_SELECTOR, f"#char-{character} table.takes thead th")]
    col = headers.index(header) + 1
    return [c.text for c in driver.find_elements(
        By.CSS_SELECTOR, f"#char-{character} table.takes tbody td:nth-child({col})")]


def test_blendshape_error_column_sorts_and_the_take_page_shows_its_finding(driver, tmp_path):
    """A corpus with the blendshapes deformer: the column beside the stds is shown and sorts by
    the error, the failed sentence last both ways; the take page above the limit lists the
    blendshape_error finding (drawn by dashboard.js) under its figures' blendshape lines."""
    out = build_blendshape_site(tmp_path / "site")
    base = out["out"].resolve().as_uri()
    _load(driver, f"{base}/qa/index.html")
    th = next(th for th in driver.find_elements(By.CSS_SELECTOR, "#char-serpent table.takes thead th")
              if th.text.strip(" ▲▼") == BLEND_LABEL)
    assert th.is_displayed() and th.get_attribute("data-sort") == "number"
    assert _column(driver, "serpent", "Sentence") == ["S0001", "S0002", "S0003"]
    assert _column(driver, "serpent", BLEND_LABEL) == ["0.2", "0.8", f"{MISSING} no weights"]
    th.find_element(By.TAG_NAME, "button").click()
    assert _column(driver, "serpent", "Sentence") == ["S0001", "S0002", "S0003"]
    th.find_element(By.TAG_NAME, "button").click()
    assert th.get_attribute("aria-sort") == "descending"
    assert _column(driver, "serpent", "Sentence") == ["S0002", "S0001", "S0003"]   # missing last
    flagged = driver.find_element(By.CSS_SELECTOR, "#char-serpent table.takes tbody tr.flagged")
    assert "blendshape_error" in flagged.text and flagged.text.startswith("S0002")
    driver.execute_script("arguments[0].scrollIntoView()", driver.find_element(By.ID, "char-serpent"))
    driver.save_screenshot(str(tmp_path / "blendshape_index.png"))
    assert _console_errors(driver) == []
    _load(driver, f"{base}/qa/takes/serpent_S0002.html")
    WebDriverWait(driver, 10).until(lambda d: d.find_elements(By.CSS_SELECTOR, "#take-findings li .badge"))
    badge = driver.find_element(By.CSS_SELECTOR, "#take-findings li")
    assert "blendshape_error" in badge.text and "above the limit 0.35 mm" in badge.text
    lines = [dt.text for dt in driver.find_elements(By.CSS_SELECTOR, "#figures dt")]
    assert sum(BLEND_LABEL in t for t in lines) == 2
    driver.save_screenshot(str(tmp_path / "blendshape_take.png"))
    assert _console_errors(driver) == []
