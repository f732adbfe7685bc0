"""``gdgen view`` in a real browser: Debian's chromium, headless, driven by Playwright.

The viewer's server runs in this process on a free port of 127.0.0.1; the page is the viser
client the installed package serves (no network). Pictures are compared on the 3D canvas
away from the control panel (right) and the software-WebGL notice (top left).
"""
import io
import os
import shutil
import socket
import time

import numpy as np
import pytest

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-quic",
        "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]
W, H = 1200, 800

if not os.path.exists(CHROMIUM) and shutil.which("chromium") is None:
    pytest.skip("needs Debian's chromium (apt-get install chromium) for the browser test", allow_module_level=True)
playwright_sync = pytest.importorskip("playwright.sync_api", reason="needs the Python playwright package (.[viewer])")
pytest.importorskip("viser", reason="needs viser (pip install -e '.[viewer]')")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def browser():
    exe = CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium")
    with playwright_sync.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True, args=ARGS)
        yield b
        b.close()


def _scene_pixels(page) -> np.ndarray:
    """The canvas screenshot (H,W,3) cropped to the 3D view: below the notice, left of the panel."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(int)
    return img[170:, :W - 340]


def _settled(page, before=None, timeout=30.0) -> np.ndarray:
    """A screenshot once two in a row agree (and differ from ``before`` if given)."""
    t0 = time.monotonic()
    last = _scene_pixels(page)
    while time.monotonic() - t0 < timeout:
        time.sleep(0.5)
        cur = _scene_pixels(page)
        if np.array_equal(cur, last) and (before is None or not np.array_equal(cur, before)):
            return cur
        last = cur
    return last


def _colour_pixels(img: np.ndarray, rgb, tol=30) -> int:
    return int((np.abs(img - np.asarray(rgb)).max(-1) <= tol).sum())


def _open(browser, viewer):
    page = browser.new_page(viewport={"width": W, "height": H})
    page.goto(viewer.url)
    page.wait_for_selector("canvas", timeout=60000)
    t0 = time.monotonic()
    while not viewer.server.get_clients() and time.monotonic() - t0 < 30:
        time.sleep(0.1)
    return page


def test_run_directory_renders_and_the_slider_moves_points(browser, run_dir):
    from gdgen.viewer.app import PALETTE, build

    v = build(run_dir, port=_free_port())
    try:
        page = _open(browser, v)
        img0 = _settled(page)
        # non-blank: the ground-truth points (dark grey) and the methods' colours are on the canvas
        assert img0.std() > 5
        assert _colour_pixels(img0, PALETTE[0]) > 100
        assert _colour_pixels(img0, PALETTE[1]) > 100 and _colour_pixels(img0, PALETTE[2]) > 100
        # the last frame: the bar has swung down 8 cm at its tip, the picture changes
        v.frame.value = v.frame.max
        img1 = _settled(page, before=img0)
        assert np.abs(img1 - img0).mean() > 0.5
        ys0 = np.argwhere((np.abs(img0 - np.asarray(PALETTE[0])).max(-1) <= 30))[:, 0].mean()
        ys1 = np.argwhere((np.abs(img1 - np.asarray(PALETTE[0])).max(-1) <= 30))[:, 0].mean()
        assert ys1 > ys0  # the ground truth moved down the image (z up)
        # colour by error: method points take viridis colours, the method colours go
        v.colour_by_error.value = True
        img2 = _settled(page, before=img1)
        assert _colour_pixels(img2, PALETTE[1]) < 0.2 * _colour_pixels(img1, PALETTE[1])
        page.close()
    finally:
        v.stop()


def test_poke_simulates_from_the_browser_button(browser, tiny_model):
    from gdgen.viewer.app import build

    model, h5 = tiny_model
    v = build(model, port=_free_port(), scene=str(h5), preset="quick", stiffness_scale=1.0)
    try:
        page = _open(browser, v)
        img0 = _settled(page)
        assert img0.std() > 5
        v.force.value = (0.0, 0.0, 1.0)  # 1 N up on the region at the free end
        v.gravity.value = (0.0, 0.0, 0.0)
        page.get_by_role("button", name="simulate").click()
        t0 = time.monotonic()
        while v.last_what_if is None and time.monotonic() - t0 < 120:
            time.sleep(0.2)
        res = v.last_what_if
        assert res is not None, "pressing simulate in the page ran no simulation"
        assert res.diverged is None and np.isfinite(res.points).all() and len(res.points) == 60
        lift = (res.points[-1] - res.points[0])[res.mask, 2].mean()
        assert lift > 1e-3  # the pushed points moved up, along the force
        v.play.value = False
        v.frame.value = int(np.argmax(np.abs(res.points - res.points[0]).max((1, 2))))
        img1 = _settled(page, before=img0)
        assert np.abs(img1 - img0).mean() > 0.2
        page.close()
    finally:
        v.stop()
