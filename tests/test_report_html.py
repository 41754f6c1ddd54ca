"""report.html (issue 16): one self-contained page per result, checked as text and in a real browser.

The browser test drives Debian's Chromium (``/usr/bin/chromium``, installed by ``make test``) with
Playwright; it keeps a screenshot of every page it opens in ``build/browser/``.
"""

from __future__ import annotations

import hashlib
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import pytest

from myocal.cli import main
from myocal.reports.html import Summary, Table, render, write_html

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = ROOT / "problems" / "width_slack.toml"
SCREENSHOTS = ROOT / "build" / "browser"
PNG_1x1 = bytes.fromhex("89504e470d0a1a0a0000000d4948445200000001000000010806000000"
                        "1f15c4890000000d49444154789c6360f8cfc0f01f0005fe02fe0def46b80000000049454e44ae426082")


class _Page(HTMLParser):
    """Tags, attributes and text of a page, for assertions without a browser."""

    def __init__(self, text):
        super().__init__()
        self.tags, self.text = [], []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)


def _summary():
    return Summary(title="Fit <b>x</b>", status_text="converged", facts=[("problem", "p <i>q</i>")],
                   tables=[Table("error", ["task", "RMS"], [["hip_flexion", "1.0"]])])


def test_page_embeds_figures_escapes_user_text_and_lists_inputs_with_checksums(tmp_path):
    (tmp_path / "curves.png").write_bytes(PNG_1x1)
    (tmp_path / "loose.png").write_bytes(PNG_1x1)
    data = tmp_path / "in" / "isometric.csv"
    data.parent.mkdir()
    data.write_text("hip_flexion_deg,moment_Nm\n0,1\n")
    md = ("# Title\n\nSubject `<script>alert(1)</script>` and <img src=x onerror=alert(2)>.\n\n"
          "| a | b |\n|---|---|\n| 1 | 2 |\n\n![curves](curves.png)\n\n![missing](missing.png)\n")
    page = render(tmp_path, _summary(), md, warnings=[{"message": "slack <b>near</b> MTU length"}, "plain"],
                  inputs=[data.parent], command="myocal fit p.toml")
    parsed = _Page(page)
    tags = [t for t, _ in parsed.tags]
    assert "script" not in tags and "b" not in tags and "i" not in tags  # user text is text, never markup
    assert not any("onerror" in a for _, a in parsed.tags)
    assert "<script>alert(1)</script>" in "".join(parsed.text)
    images = {a.get("data-file"): a["src"] for t, a in parsed.tags if t == "img"}
    assert images["curves.png"].startswith("data:image/png;base64,")
    assert images["loose.png"].startswith("data:image/png;base64,")  # a figure the Markdown does not name
    assert not any(a.get("src", "").startswith("data:") for t, a in parsed.tags if t == "img" and a.get("alt") ==
                   "missing")  # a missing figure stays a (broken) link: the browser test would catch it
    assert "table" in tags
    assert hashlib.sha256(data.read_bytes()).hexdigest() in page
    assert "myocal fit p.toml" in page
    assert page.count("<h1>") == 1  # the Markdown's own title is not repeated
    assert 'id="warnings"' in page and "2 warnings" in page
    assert not re.search(r'(src|href)="(https?:)?//', page)  # nothing loaded from elsewhere


def test_page_without_warnings_has_no_warning_box(tmp_path):
    page = render(tmp_path, _summary(), "text\n")
    assert 'id="warnings"' not in page and 'id="summary"' in page


def test_write_html_is_atomic_and_leaves_no_temporary(tmp_path):
    write_html(tmp_path, _summary(), "x\n")
    assert [p.name for p in tmp_path.iterdir()] == ["report.html"]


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


def check_in_browser(html_file: Path, screenshot_name: str) -> dict:
    """Open ``html_file`` in headless Chromium: no errors, every image loaded, no request leaving the file,
    the summary's status line on the first screen; a screenshot of that screen is kept."""
    from playwright.sync_api import sync_playwright

    executable = _chromium()
    errors, requests = [], []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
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
            browser.close()
    assert errors == [], errors
    assert requests == [], requests
    assert images, "the page has no figure"
    assert all(i["complete"] and i["width"] > 0 for i in images), images
    assert visible and status["y"] + status["height"] <= 800 and summary["y"] < 800, (status, summary)
    return {"images": images}


def test_fit_report_renders_in_chromium(tmp_path, capsys):
    out = tmp_path / "fit"
    assert main(["fit", str(PROBLEM), "--out", str(out), "--quiet"]) == 0
    assert "report.html" in capsys.readouterr().out
    seen = check_in_browser(out / "report.html", "fit_report.png")
    assert {i["file"] for i in seen["images"]} >= {"moments.png", "estimates.png"}
    assert (SCREENSHOTS / "fit_report.png").stat().st_size > 10_000
