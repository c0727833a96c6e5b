"""The operator page at `/`, in real headless Chromium (Debian `chromium` + `chromium-driver`, Selenium).

A real `strm serve` with one region whose bundle carries a satellite preview; a stream over gRPC
(the client library) leaves a live track; the page must draw the region over its preview, the
track, the latest frame and GMP, and the track of a video uploaded through its form (REST).
The screenshot is saved to tests/artifacts/operator-page.png (git-ignored).
"""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from service_support import ADMIN_KEY, CLIENT_KEY, WEST, drive_frames, jpeg, make_bundle, pack

pytestmark = pytest.mark.e2e  # Chromium against a live server

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
STATIC = Path(__file__).resolve().parents[2] / "service" / "static"
NORM = (47.99, 10.99, 48.03, 11.05)


def _preview_rgb(h=120, w=150) -> np.ndarray:
    """A recognisable synthetic 'satellite' tile: a grid of streets over green."""
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = (60, 110, 50)
    img[::20, :] = (200, 200, 200)
    img[:, ::20] = (200, 200, 200)
    return img


@pytest.fixture(scope="module")
def server(server):
    """(conftest.py's `server` with west@1 uploaded, west's bundle with its preview, the server's workdir)."""
    from strm.export.preview import add_preview

    work = server.workdir
    bundle = make_bundle(work / "west", "west", NORM, WEST, seed=81)
    add_preview(bundle, _preview_rgb())
    r = httpx.post(f"{server.rest}/v1/models", headers={"authorization": f"Bearer {ADMIN_KEY}"},
                   files={"bundle": ("b.tar.gz", pack(bundle), "application/gzip")}, timeout=60)
    assert r.status_code == 201, r.text
    return server, bundle, work


def test_static_page_needs_no_network_beyond_its_server():
    for f in STATIC.iterdir():
        text = f.read_text()
        urls = [u for u in re.findall(r"https?://[^\s\"')]+", text) if u != "http://www.w3.org/2000/svg"]
        assert not urls, f"{f.name} refers to {urls}"


def test_preview_and_tracks_endpoints(server):
    srv, bundle, _ = server
    h = {"authorization": f"Bearer {CLIENT_KEY}"}
    r = httpx.get(f"{srv.rest}/v1/models/west/preview.png", headers=h)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content == (bundle / "preview.png").read_bytes()
    assert httpx.get(f"{srv.rest}/v1/models/west/preview.png").status_code == 401
    assert httpx.get(f"{srv.rest}/v1/tracks/no-such-session/frame.jpg", headers=h).status_code == 404
    page = httpx.get(f"{srv.rest}/")
    assert page.status_code == 200 and "/ui/app.js" in page.text


def _stream_a_track(srv, n=14):
    from strm_client import Client

    frames = [(3000.0 + i, jpeg(rgb)) for i, rgb in enumerate(drive_frames(n, seed=82))]
    with Client(srv.grpc_target, api_key=CLIENT_KEY) as client:
        results = list(client.stream(iter(frames), prior=(48.01, 11.01)))
    assert len(results) == n and all(r.ok for r in results)
    return results


def _write_video(path: Path, n=12, fps=2.0) -> Path:
    rgbs = drive_frames(n, seed=83)
    h, w = rgbs[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert out.isOpened()
    for rgb in rgbs:
        out.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    out.release()
    return path


def _driver(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    for exe in (CHROMIUM, CHROMEDRIVER):
        assert shutil.which(exe), f"{exe} is missing: apt-get install -y chromium chromium-driver (.ci/run does)"
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", "--window-size=1400,1000", f"--user-data-dir={tmp_path / 'chrome-profile'}"):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)


@pytest.fixture
def driver(tmp_path):
    """A headless Chromium for one test, closed after it."""
    browser = _driver(tmp_path)
    yield browser
    browser.quit()


def _type_key(driver, key: str) -> None:
    """Type an API key into the page's field, as its user does (never into the URL)."""
    from selenium.webdriver.common.by import By

    field = driver.find_element(By.ID, "api-key")
    field.clear()
    field.send_keys(key)
    driver.execute_script("arguments[0].dispatchEvent(new Event('change'))", field)


def _wait(driver, js: str, timeout=30.0, what=""):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = driver.execute_script(js)
        if value:
            return value
        time.sleep(0.2)
    logs = ""
    try:
        logs = driver.get_log("browser")
    except Exception:
        pass
    raise AssertionError(f"timed out waiting for {what or js}; browser log: {logs}")


def test_operator_page_renders_regions_tracks_and_an_uploaded_video(server, driver, tmp_path):
    from selenium.webdriver.common.by import By

    srv, _, work = server
    results = _stream_a_track(srv)
    sid = results[0].session_id
    video = _write_video(tmp_path / "upload.mp4")
    driver.get(f"{srv.rest}/")  # no key in the URL: it is typed into the page, which sends it as a header
    _type_key(driver, CLIENT_KEY)
    # the region box, drawn over its preview image
    _wait(driver, "return document.querySelectorAll('#regions rect.region[data-ref=\"west@1\"]').length == 1",
          what="region box")
    _wait(driver, "const i = document.querySelector('#previews image.preview');"
                  "return i && i.getAttribute('href').startsWith('blob:')", what="region preview image")
    box = driver.execute_script("const r = document.querySelector('rect.region').getBBox();"
                                "return [r.width, r.height]")
    assert box[0] > 100 and box[1] > 100, box  # the region fills the map
    # the streamed session's track, with one vertex per fix
    n_points = _wait(driver, f"const p = document.querySelector('polyline.track[data-session=\"{sid}\"]');"
                             "return p && p.points.numberOfItems", what="session track")
    assert n_points == len(results)
    assert driver.find_element(By.CSS_SELECTOR, f"#sessions tr[data-session='{sid}']")
    # the latest frame and GMP of the selected session
    _wait(driver, "const a = document.getElementById('fpp'), b = document.getElementById('gmp');"
                  "return a.complete && a.naturalWidth > 0 && b.complete && b.naturalWidth > 0",
          what="FPP frame and GMP images")
    # upload a video through the form: REST localize, the track is plotted
    driver.find_element(By.ID, "video").send_keys(str(video))
    driver.find_element(By.ID, "upload-button").click()
    n_up = _wait(driver, "const p = document.getElementById('upload-polyline');"
                         "return p && p.points.numberOfItems", timeout=60, what="uploaded video track")
    assert n_up >= 5
    assert "fixes of" in driver.find_element(By.ID, "upload-status").text
    time.sleep(0.5)
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "operator-page.png"
    assert driver.save_screenshot(str(shot))
    print(f"screenshot: {shot}")
    assert shot.stat().st_size > 10_000


def test_the_page_lists_only_active_sessions_in_distinct_colours_and_no_broken_images(server, driver):
    from selenium.webdriver.common.by import By

    from service_support import OTHER_KEY
    from strm_client import Client

    srv, _, _ = server
    driver.get(f"{srv.rest}/?active_s=4")
    _type_key(driver, OTHER_KEY)  # a key with no sessions yet
    _wait(driver, "return document.querySelectorAll('#regions rect.region').length == 1", what="region box")
    # before any data: no image element shows (no broken-image icon), the placeholders do
    shown = driver.execute_script(
        "return ['fpp', 'gmp'].map(id => { const i = document.getElementById(id);"
        " return [i.hidden, getComputedStyle(i.nextElementSibling).display]; })")
    assert shown == [[True, "flex"], [True, "flex"]], shown

    sids = []
    with Client(srv.grpc_target, api_key=OTHER_KEY) as client:
        for k in range(10):  # more sessions than the old 8-colour palette had
            frames = [(5000.0 + 100 * k + i, jpeg(rgb)) for i, rgb in enumerate(drive_frames(3, seed=90 + k))]
            sids.append(list(client.stream(iter(frames), prior=(48.01, 11.01)))[0].session_id)
    _wait(driver, f"return document.querySelectorAll('polyline.track').length == {len(sids)}", what="ten tracks")
    colours = driver.execute_script(
        "return [...document.querySelectorAll('polyline.track')].map(p => getComputedStyle(p).stroke)")
    assert len(set(colours)) == len(sids), colours
    _wait(driver, "const a = document.getElementById('fpp'); return !a.hidden && a.naturalWidth > 0",
          what="the selected session's frame")
    # while fresh they are listed; once no fix came for active_s they are idle: faded, not listed
    assert _wait(driver, "return document.querySelectorAll('#sessions tbody tr').length") == len(sids)
    _wait(driver, "return document.querySelectorAll('#sessions tbody tr').length == 0", timeout=20,
          what="idle sessions leave the table")
    assert driver.execute_script("return document.querySelectorAll('polyline.track.idle').length") == len(sids)
    assert f"{len(sids)} idle" in driver.find_element(By.ID, "replica").text


def test_the_page_asks_for_a_key_and_is_not_green_while_its_calls_are_refused(server, driver):
    srv, _, _ = server
    note_shown = "return !document.getElementById('key-note').hidden"
    driver.get(f"{srv.rest}/")
    badge = _wait(driver, "const s = document.getElementById('status');"
                          "return s.className.includes('warn') && s.textContent", what="a warning badge")
    assert "no API key" in badge and driver.execute_script(note_shown)  # ready, but nothing can be read
    _type_key(driver, "not-a-key")
    _wait(driver, "return document.getElementById('status').textContent.includes('refused')", what="a refused key")
    _type_key(driver, CLIENT_KEY)
    _wait(driver, "return document.getElementById('status').className == 'pill ok'", what="the green badge")
    assert driver.execute_script(note_shown) is False  # the note is gone once the key is taken


def test_the_latest_frame_follows_the_active_session(server, driver):
    from service_support import OTHER_KEY
    from strm_client import Client

    srv, _, _ = server
    with Client(srv.grpc_target, api_key=OTHER_KEY) as client:
        old = list(client.stream(iter([(7000.0 + i, jpeg(rgb)) for i, rgb in enumerate(drive_frames(3, seed=70))]),
                                 prior=(48.01, 11.01)))[0].session_id
        time.sleep(3)  # the first session goes idle (active_s=2)
        driver.get(f"{srv.rest}/?active_s=2")
        _type_key(driver, OTHER_KEY)
        _wait(driver, f"return document.querySelector('polyline.track[data-session=\"{old}\"]')", what="old track")

        def frames():
            for i, rgb in enumerate(drive_frames(12, seed=71)):
                time.sleep(0.25)
                yield 8000.0 + i, jpeg(rgb)

        new = None
        for r in client.stream(frames(), prior=(48.01, 11.01)):
            new = r.session_id
        _wait(driver, f"return document.getElementById('selected').textContent == '{new[:10]}'",
              what="the active session selected")
        legend = driver.execute_script(
            f"return document.querySelector('#legend span[data-session=\"{old}\"]').className")
        assert legend == "idle"  # its swatch is faded, as its track is
