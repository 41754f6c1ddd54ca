"""report.html (issue 16): one self-contained page per result, checked as text and in a real browser.

The browser test drives Debian's Chromium (``/usr/bin/chromium``, installed by ``make test``) with
Playwright; it keeps a screenshot of every page it opens in ``build/browser/``.
"""

from __future__ import annotations

import hashlib
import re
from html.parser import HTMLParser
from pathlib import Path


from myocal.cli import main
from myocal.reports.html import Summary, Table, render, write_html

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = ROOT / "problems" / "width_slack.toml"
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


def test_links_and_images_from_user_text_cannot_run_script_or_load_from_elsewhere(tmp_path):
    (tmp_path / "fig.png").write_bytes(PNG_1x1)
    md = ("Subject [l](javascript:alert(3)) and [m](JaVaScRiPt:alert(4)) and [d](data:text/html,x) and "
          "[p](//evil.example/x)\n\n![b](https:/evil.example/t.png) ![c](../fig.png) ![e](fig.png)\n\n"
          "[ok](width_slack/report.html) [web](https://doi.org/10.1115/1.2834295)\n")
    page = render(tmp_path, _summary(), md)
    parsed = _Page(page)
    hrefs = [a["href"] for t, a in parsed.tags if t == "a"]
    assert hrefs.count("#") == 4 and "width_slack/report.html" in hrefs and "https://doi.org/10.1115/1.2834295" in hrefs
    sources = [a["src"] for t, a in parsed.tags if t == "img"]
    assert len(sources) == 1 and sources[0].startswith("data:image/png;base64,")  # only the folder's own figure
    assert page.count("figure not available") == 2


def test_page_without_warnings_has_no_warning_box(tmp_path):
    page = render(tmp_path, _summary(), "text\n")
    assert 'id="warnings"' not in page and 'id="summary"' in page


def test_write_html_is_atomic_and_leaves_no_temporary(tmp_path):
    write_html(tmp_path, _summary(), "x\n")
    assert [p.name for p in tmp_path.iterdir()] == ["report.html"]


def test_fit_report_renders_in_chromium(tmp_path, capsys, in_browser):
    out = tmp_path / "fit"
    assert main(["fit", str(PROBLEM), "--out", str(out), "--quiet"]) == 0
    assert "report.html" in capsys.readouterr().out
    seen = in_browser(out / "report.html", "fit_report.png")
    assert {i["file"] for i in seen["images"]} >= {"moments.png", "estimates.png"}
    assert seen["screenshot"].stat().st_size > 10_000


def test_compare_report_renders_in_chromium(tmp_path, in_browser):
    out = tmp_path / "compare"
    problems = [str(ROOT / "problems" / f"{n}.toml") for n in ("theoretical", "width_slack")]
    assert main(["compare", *problems, "--out", str(out)]) == 0
    seen = in_browser(out / "report.html", "compare_report.png")
    assert {i["file"] for i in seen["images"]} == {"errors.png"}
    # each calibration's own page beside it
    in_browser(out / "width_slack" / "report.html", "compare_width_slack_report.png")
