import gc
import os
import shutil
import threading
import warnings
from pathlib import Path

import numpy as np
import pytest

from myocal.body.leg import load_leg


@pytest.fixture(scope="session", autouse=True)
def _compile_cache(tmp_path_factory):
    """Element functions compiled by the tests (myocal.runtime.compiled) go to a folder of this run,
    not to the user's cache: every run builds them from nothing, as a fresh installation does."""
    previous = os.environ.get("MYOCAL_CACHE")
    os.environ["MYOCAL_CACHE"] = str(tmp_path_factory.mktemp("compile_cache"))
    yield
    if previous is None:
        os.environ.pop("MYOCAL_CACHE", None)
    else:
        os.environ["MYOCAL_CACHE"] = previous


@pytest.fixture(scope="session")
def leg():
    return load_leg()


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)


#: where the browser test keeps its screenshots (git-ignored)
SCREENSHOTS = Path(__file__).resolve().parents[1] / "build" / "browser"


def _chromium():
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip("Debian's chromium is not installed (make test installs it with apt-get where it can: root and "
                    "a package registry are needed); report.html was not checked in a browser")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[test]'); report.html was not checked in a browser")
    return path


#: Chromium as the machine allows it: no sandbox as root, and no background connections to a closed network
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage"]


@pytest.fixture(scope="module")  # per module: no browser process lingers through the rest of the run
def _chromium_browser():
    from playwright.sync_api import sync_playwright

    executable = _chromium()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        yield browser
        browser.close()
    # Playwright's event loop leaves threads behind: asyncio's child watcher ("asyncio-waitpid-N", until
    # its driver process is reaped) and the idle workers of the loop's default executor ("asyncio_N",
    # until the closed loop's executor is collected).  While they run, parallel_map refuses to fork (a
    # process with threads) and every later test in this process would map serially.
    gc.collect()
    for thread in threading.enumerate():
        if thread is not threading.main_thread() and thread.name.startswith("asyncio"):
            thread.join(timeout=30)
            if thread.is_alive():
                warnings.warn(f"{thread.name} (Playwright's event loop) still runs: later tests in this process "
                              "will map serially")


@pytest.fixture
def in_browser(_chromium_browser):
    """``in_browser(html_file, screenshot_name, figures=True)`` opens a report page in headless Chromium and
    asserts: no console or page errors, every image loaded (and, with ``figures``, at least one), no request
    leaving the file, the summary's status line on the first screen (1280 x 800). The screenshot of that
    screen is kept in ``build/browser/``."""
    return lambda html_file, name, figures=True: _check_page(_chromium_browser, html_file, name, figures)


def _check_page(browser, html_file: Path, screenshot_name: str, figures: bool = True) -> dict:
    errors, requests = [], []
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    try:
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("request", lambda r: requests.append(r.url) if not r.url.startswith(("file:", "data:")) else None)
        page.goto(html_file.resolve().as_uri(), wait_until="load")
        images = page.evaluate("Array.from(document.images).map(i => ({file: i.dataset.file, complete: i.complete,"
                               " width: i.naturalWidth}))")
        status = page.locator("#status").bounding_box()
        summary = page.locator("#summary").bounding_box()
        visible = page.locator("#status").is_visible()
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SCREENSHOTS / screenshot_name))
    finally:
        page.close()
    assert errors == [], errors
    assert requests == [], requests
    assert images or not figures, "the page has no figure"
    assert all(i["complete"] and i["width"] > 0 for i in images), images
    assert visible and status["y"] + status["height"] <= 800 and summary["y"] < 800, (status, summary)
    return {"images": images, "screenshot": SCREENSHOTS / screenshot_name}


