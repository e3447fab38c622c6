"""`infer.py app` in a real browser: Debian's headless Chromium driven by selenium through the system
chromedriver (no browser download). One app server (and its worker process) and one browser per module.

Without Chromium these tests fail when CI is set (.ci/run sets it) and skip with the reason elsewhere.
VGGT3_APP_SCREENSHOTS=DIR writes the page before and after a run to DIR/app_before.png, app_after.png
(docs/images holds the committed ones: VGGT3_APP_SCREENSHOTS=docs/images pytest -n 0 tests/test_app_browser.py).
"""

import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
import zipfile

import numpy as np
import pytest
from PIL import Image
from util import SHARED

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHOTOS = os.path.join(SHARED, "data", "vggt_examples", "kitchen", "images")
EXAMPLE = os.path.join(ROOT, "vggt3_jax", "demo", "example")
WIDTH, HEIGHT = 1280, 800


def _missing(reason: str):
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (CI is set: the browser tests must run)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser():
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        _missing("selenium is not installed: pip install -e '.[test]'")
    chrome = next(filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome"))), None)
    driver = shutil.which("chromedriver")
    if chrome is None or driver is None:
        _missing("no headless Chromium here: apt-get install chromium chromium-driver")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chrome
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={WIDTH},{HEIGHT}",
              "--use-angle=swiftshader", "--enable-unsafe-swiftshader"):  # WebGL without a GPU
        opts.add_argument(a)
    d = webdriver.Chrome(service=Service(driver), options=opts)
    d.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                      {"width": WIDTH, "height": HEIGHT, "deviceScaleFactor": 1, "mobile": False})
    yield d
    d.quit()


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from vggt3_jax.cli import app as app_mod

    out = tmp_path_factory.mktemp("app") / "runs"
    the_app, httpd = app_mod.start(str(out), port=0)
    yield the_app, f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    the_app.close()


def _wait(fn, timeout=60.0, what="the page"):
    end = time.time() + timeout
    while time.time() < end:
        value = fn()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def _open(browser, url):
    browser.switch_to.default_content()
    browser.get(url)
    _wait(lambda: browser.execute_script("return document.body.dataset.ready === '1'"), what="a session")
    return browser.execute_script("return document.body.dataset.session")


def _text(browser, css):
    return browser.find_element("css selector", css).text


def _screenshot(browser) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(browser.get_screenshot_as_png())).convert("RGB")).astype(np.int16)


def _drawn(browser) -> int:
    """The viewer's own count of the points it sent to the browser (its panel, in the DOM)."""
    m = re.search(r"([\d,]+) points drawn", browser.find_element("tag name", "body").text)
    return int(m.group(1).replace(",", "")) if m else -1


def _view_pixels(browser, left: int = 0) -> np.ndarray:
    """The 3D view's pixels: the page right of `left`, without viser's panel (the right 340 px) and its
    axes gizmo (the bottom-left corner); viser's note that WebGL runs in software is hidden first."""
    browser.execute_script("""for (const e of document.querySelectorAll('[class*="Notification"]'))
        if (e.textContent.includes('Software WebGL')) e.style.display = 'none';""")
    img = _screenshot(browser)[:, left:WIDTH - 340].copy()
    img[-80:, :80] = 255
    return img


def _drawn_view(browser) -> np.ndarray:
    """The view once the points have reached the canvas (a moment after the panel's count) and stay."""
    shots = [_view_pixels(browser)]
    end = time.time() + 30
    while time.time() < end and not (_extent(shots[-1]) > 0 and len(shots) > 1 and
                                     np.array_equal(shots[-1], shots[-2])):
        time.sleep(0.5)
        shots.append(_view_pixels(browser))
    return shots[-1]


def _extent(img: np.ndarray) -> float:
    """The share of the view that the drawn scene's bounding box spans (background: white)."""
    mask = np.abs(img - 255).max(-1) > 40
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return 0.0 if not len(rows) else float(np.ptp(rows) + 1) * float(np.ptp(cols) + 1) / mask.size


def _save(browser, name):
    folder = os.environ.get("VGGT3_APP_SCREENSHOTS")
    if folder:
        os.makedirs(folder, exist_ok=True)
        browser.save_screenshot(os.path.join(folder, name))


def test_page_loads_with_its_controls(app, browser):
    the_app, url = app
    _open(browser, url)
    assert browser.title.startswith("vggt3-jax")
    for css in ("#files", "#checkpoint", "#mode", "#conf", "#steps", "#ba", "#focal", "#run"):
        assert browser.find_element("css selector", css)
    assert browser.find_element("css selector", "#checkpoint").get_attribute("value") == "demo"
    assert not browser.find_element("css selector", "#run").is_enabled()  # nothing uploaded yet
    first = browser.current_window_handle
    sid = browser.execute_script("return document.body.dataset.session")
    browser.switch_to.new_window("tab")  # a second tab: a session of its own
    try:
        other = _open(browser, url)
    finally:
        browser.close()
        browser.switch_to.window(first)
    assert other != sid and len({the_app.sessions[sid].folder, the_app.sessions[other].folder}) == 2


def test_a_text_file_named_jpg_is_refused_in_the_page(app, browser, tmp_path):
    the_app, url = app
    sid = _open(browser, url)
    bad = tmp_path / "notes.jpg"
    bad.write_text("not a photo\n")
    browser.find_element("css selector", "#files").send_keys(str(bad))
    _wait(lambda: _text(browser, "#error"), what="the error")
    assert "notes.jpg: not a JPEG file (it holds text); expected a JPEG image" in _text(browser, "#error")
    assert the_app.sessions[sid].uploads == {}  # refused, and nothing kept of it
    assert not os.listdir(os.path.join(the_app.sessions[sid].folder, "uploads"))
    assert json.load(urllib.request.urlopen(f"{url}/api/status?session={sid}"))["state"] == "idle"  # still up
    browser.execute_script("""const dt = new DataTransfer();  // a file dropped on the box, as a user drops it
        dt.items.add(new File(["<html></html>"], "dropped.png"));
        document.getElementById('drop').dispatchEvent(new DragEvent('drop', {dataTransfer: dt, bubbles: true}));""")
    _wait(lambda: "dropped.png" in _text(browser, "#error"), what="the dropped file's error")
    assert "dropped.png: not a PNG file (it holds text); expected a PNG image" in _text(browser, "#error")


def test_upload_limit_and_separate_tabs(app):
    the_app, url = app

    def call(method, path, data=None):
        try:
            return json.load(urllib.request.urlopen(urllib.request.Request(url + path, data, method=method)))
        except urllib.error.HTTPError as e:
            return json.load(e)

    a, b = (call("POST", "/api/session")["session"] for _ in range(2))
    rebound = urllib.request.Request(f"{url}/api/status?session={a}", headers={"Host": "attacker.example"})
    with pytest.raises(urllib.error.HTTPError) as refused:  # a page whose name resolves to 127.0.0.1
        urllib.request.urlopen(rebound)
    assert refused.value.code == 403
    photo = open(os.path.join(EXAMPLE, sorted(os.listdir(EXAMPLE))[0]), "rb").read()
    assert call("PUT", f"/api/upload?session={a}&name=v.png", photo)["uploads"] == ["v.png"]
    assert call("GET", f"/api/status?session={b}")["uploads"] == []  # the other tab sees nothing of it
    assert the_app.sessions[a].folder != the_app.sessions[b].folder
    limit, the_app.max_upload = the_app.max_upload, len(photo) + 10
    try:
        err = call("PUT", f"/api/upload?session={a}&name=w.png", photo)["error"]
    finally:
        the_app.max_upload = limit
    assert "w.png:" in err and "--max-upload-mb" in err
    assert call("PUT", f"/api/upload?session={a}&name=x.txt", b"hi")["error"].startswith("x.txt: not an image")
    assert call("PUT", f"/api/upload?session={a}&name=v.png", b"hi")["error"].startswith("v.png: not a PNG")
    with open(the_app.sessions[a].uploads["v.png"], "rb") as f:
        assert f.read() == photo  # the good file of that name stays
    assert sorted(os.listdir(os.path.dirname(the_app.sessions[a].uploads["v.png"]))) == ["v.png"]
    assert call("PUT", f"/api/upload?session={a}&name=clip.mp4", b"hi")["error"] == \
        "clip.mp4: not a readable video; expected a video OpenCV can decode"
    assert call("PUT", f"/api/upload?session={a}&name=../../up.png", photo)["uploads"] == ["up.png", "v.png"]
    assert "expected a percentile" in call("POST", f"/api/run?session={a}", b'{"conf_percentile": 101}')["error"]
    assert "expected a JSON object" in call("POST", f"/api/run?session={a}", b"[1]")["error"]
    assert call("POST", f"/api/run?session={a}", b'{"checkpoint": "/no/such/checkpoint"}')["state"] == "queued"
    done = _wait(lambda: (st := call("GET", f"/api/status?session={a}"))["state"] == "error" and st, 60, "the error")
    assert "/no/such/checkpoint" in done["error"] and "internal error" not in done["error"]


def test_bad_flags_are_one_line_and_exit_2(capsys):
    from vggt3_jax.cli import infer

    for argv, line in ((["--size", "15"], "--size 15: expected a positive multiple of 14"),
                       (["--max-upload-mb", "0"], "--max-upload-mb 0: expected a positive number of megabytes")):
        assert infer.main(["app", *argv]) == 2
        assert line in capsys.readouterr().err
    # the vggt3-app console script is `infer.py app`
    run = subprocess.run([sys.executable, "-c", "from vggt3_jax.cli.entry import app; app()", "--port", "70000"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "--port 70000: expected a port number in 0-65535" in run.stderr


@pytest.fixture(scope="module")
def finished(app, browser):
    """Three shared photos uploaded and reconstructed in the page: (session id, its folder)."""
    if not os.path.isdir(PHOTOS):
        pytest.skip(f"the shared photos are not here ({PHOTOS}: ../shared is absent)")
    the_app, url = app
    sid = _open(browser, url)
    photos = [os.path.join(PHOTOS, n) for n in sorted(os.listdir(PHOTOS))[:3]]
    _upload(browser, photos)
    browser.find_element("css selector", "#conf").clear()
    browser.find_element("css selector", "#conf").send_keys("30")
    _save(browser, "app_before.png")
    browser.find_element("css selector", "#run").click()
    _wait(lambda: _text(browser, "#status"), 30, "progress in the page")
    _wait(lambda: browser.find_element("css selector", "#result").is_displayed() or _text(browser, "#error"),
          300, "the result")
    assert not _text(browser, "#error")
    return sid, the_app.sessions[sid].folder


def test_reconstruction_is_drawn_and_its_slider_filters_points(app, browser, finished):
    from selenium.webdriver.common.keys import Keys

    sid, folder = finished
    views = [li.text for li in browser.find_elements("css selector", "#views li")]
    assert views == sorted(os.listdir(PHOTOS))[:3]
    assert os.path.isfile(os.path.join(folder, "result", "points.ply"))
    browser.switch_to.frame(browser.find_element("css selector", "#viewer"))
    first = _wait(lambda: max(_drawn(browser), 0), what="the viewer's points")
    img = _drawn_view(browser)
    browser.switch_to.default_content()
    _save(browser, "app_after.png")
    assert img.std() > 20 and _extent(img) > 0.15  # not blank: the scene's points, filling the view
    browser.switch_to.frame(browser.find_element("css selector", "#viewer"))
    thumb = browser.find_elements("css selector", "[role=slider]")[0]  # confidence percentile, 50 at first
    thumb.send_keys(Keys.END)  # to 99, as a user drags it
    after = _wait(lambda: _drawn(browser) if _drawn(browser) not in (first, -1) else 0, what="a redraw")
    assert 0 < after < first
    browser.switch_to.default_content()


def test_downloads(app, finished):
    sid, folder = finished
    _, url = app
    get = lambda what: urllib.request.urlopen(f"{url}/api/download?what={what}&session={sid}").read()
    assert get("ply") == open(os.path.join(folder, "result", "points.ply"), "rb").read()
    assert get("glb")[:4] == b"glTF"
    names = zipfile.ZipFile(io.BytesIO(get("zip"))).namelist()
    assert {"result/points.ply", "result/scene.glb", "result/cameras.json"} <= set(names)
    assert {"sparse/0/cameras.bin", "sparse/0/images.bin"} <= set(zipfile.ZipFile(io.BytesIO(get("colmap"))).namelist())


def test_viewer_of_a_saved_folder_renders_framed(browser, finished):
    from vggt3_jax.cli.viewer import serve

    _, folder = finished
    server, view = serve(os.path.join(folder, "result"), port=0, block=False)
    try:
        browser.switch_to.default_content()
        browser.get(f"http://127.0.0.1:{server.get_port()}/")
        n = _wait(lambda: max(_drawn(browser), 0), what="the viewer's points")
        assert n == len(view.rec.points(50.0)[0])
        img = _drawn_view(browser)
        _save(browser, "viewer.png")
        assert _extent(img) > 0.15  # the first view frames the scene (it used to span ~3 % of the page)
    finally:
        server.stop()



def _upload(browser, paths):
    """The files chosen in the page's picker, waited for until the page lists them all."""
    browser.find_element("css selector", "#files").send_keys("\n".join(paths))
    _wait(lambda: len(browser.find_elements("css selector", "#uploads li")) == len(paths),
          what=f"{len(paths)} uploads")

@pytest.mark.slow
def test_bundle_adjustment_from_the_page_shows_both_cameras(app, browser):
    the_app, url = app
    sid = _open(browser, url)
    _upload(browser, [os.path.join(EXAMPLE, n) for n in sorted(os.listdir(EXAMPLE))[:4]])
    browser.find_element("css selector", "#ba").click()
    browser.find_element("css selector", "#focal").send_keys("60")
    browser.find_element("css selector", "#run").click()
    _wait(lambda: browser.find_element("css selector", "#result").is_displayed() or _text(browser, "#error"),
          300, "the result")
    assert not _text(browser, "#error") and "(bundle adjusted)" in _text(browser, "#summary")
    result = os.path.join(the_app.sessions[sid].folder, "result")
    assert os.path.isfile(os.path.join(result, "bundle_adjustment.json"))
    assert json.load(open(os.path.join(result, "cameras.json")))  # saved whole
    browser.switch_to.frame(browser.find_element("css selector", "#viewer"))
    _wait(lambda: max(_drawn(browser), 0), what="the viewer's points")
    panel = browser.find_element("tag name", "body").text.split("\n")
    values = browser.execute_script("return [...document.querySelectorAll('input')].map((e) => e.value)")
    browser.switch_to.default_content()
    assert "cameras" in panel and "bundle adjusted" in values  # the predicted/refined toggle, refined shown


@pytest.mark.slow
def test_a_worker_that_dies_fails_its_run_in_the_page_and_is_replaced(app, browser):
    the_app, url = app
    sid = _open(browser, url)
    _upload(browser, [os.path.join(EXAMPLE, n) for n in sorted(os.listdir(EXAMPLE))[:4]])
    browser.find_element("css selector", "#run").click()
    _wait(lambda: the_app.sessions[sid].state == "running", 60, "the run to start")
    dead = the_app.worker
    dead.kill()  # as the kernel's out-of-memory killer would
    _wait(lambda: _text(browser, "#error"), 60, "the error")
    assert f"the worker process ended during the run (exit code {-signal.SIGKILL})" in _text(browser, "#error")
    assert the_app.worker is not dead and the_app.worker.is_alive()
    browser.find_element("css selector", "#run").click()  # the next run goes to the new worker
    _wait(lambda: browser.find_element("css selector", "#result").is_displayed() or _text(browser, "#error"),
          300, "the result")
    assert not _text(browser, "#error")
    assert len(browser.find_elements("css selector", "#views li")) == 4


@pytest.mark.slow
def test_stopping_the_server_leaves_no_half_written_output(tmp_path):
    out = tmp_path / "runs"
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "infer.py"), "app", "--host", "0.0.0.0", "--port",
                             "0", "--output", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        port = int(re.search(r"localhost:(\d+)", line).group(1))
        url = f"http://127.0.0.1:{port}"
        post = lambda path, data=b"": json.load(urllib.request.urlopen(urllib.request.Request(url + path, data)))
        sid = post("/api/session")["session"]
        for n in sorted(os.listdir(EXAMPLE)):
            with open(os.path.join(EXAMPLE, n), "rb") as f:
                urllib.request.urlopen(urllib.request.Request(f"{url}/api/upload?session={sid}&name={n}", f.read(),
                                                              method="PUT"))
        post(f"/api/run?session={sid}", b"{}")
        status = lambda: json.load(urllib.request.urlopen(f"{url}/api/status?session={sid}"))
        _wait(lambda: status()["phase"].startswith("reconstructing"), 120, "the run to start")
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert "anyone who can reach this machine on the network can use the app" in stderr
    assert "stopped: finished runs are in" in stdout
    session = out / sid
    assert sorted(os.listdir(session)) == ["uploads"]  # no result, no hidden temporary folder
    assert sorted(os.listdir(session / "uploads")) == sorted(os.listdir(EXAMPLE))
