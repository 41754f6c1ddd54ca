"""The newcomer's first hour: a short README whose Python example runs, and a documentation site that
builds (``make docs``, warnings as errors, its examples executed) and renders in a browser."""

import json
import os
import re
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SITE = ROOT / "build" / "docs"
#: the worked examples the documentation must have, each executed by the build and showing a figure
EXAMPLES = ("plot_01_paper_fit", "plot_02_loop_planted_effect", "plot_03_stretch_calibration", "plot_04_c_export",
            "plot_05_opensim_round_trip")
#: `make test` builds the site first and says so; elsewhere a missing or stale site skips with the reason
BUILT_BY_MAKE = os.environ.get("MYOCAL_DOCS_BUILT") == "1"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def documented_keys(page: Path, heading: str) -> set:
    """The keys in the first column of the table under ``heading`` (``a``, ``b`` in one cell count as two)."""
    section = page.read_text().split(f"## {heading}", 1)[1].split("\n## ", 1)[0]
    keys = set()
    for line in section.splitlines():
        if line.startswith("| `"):
            keys |= set(re.findall(r"`([A-Za-z_0-9]+)`", line.split("|")[1]))
    return keys


def test_the_readme_is_short_and_has_one_python_example():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    blocks = python_blocks(text)
    assert len(blocks) == 1 and 15 <= len(blocks[0].splitlines()) <= 30


@pytest.mark.slow
def test_the_readme_example_runs_and_fit_json_has_the_documented_keys(tmp_path, monkeypatch, capsys):
    """The README's example, run as a user would from the clone (here a copy of its problems and subjects,
    so nothing is written into the repository), prints what it says; the fit.json it writes has exactly
    the top-level keys the format reference documents."""
    for folder in ("problems", "subjects"):
        os.symlink(ROOT / folder, tmp_path / folder)
    monkeypatch.chdir(tmp_path)
    exec(compile(python_blocks(README.read_text())[0], str(README), "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    assert "Solve_Succeeded RMS" in out and "soleus width" in out
    doc = json.loads((tmp_path / "results" / "readme_fit" / "fit.json").read_text())
    assert doc["success"] and (tmp_path / "results" / "readme_fit" / "report.html").is_file()
    assert set(doc) == documented_keys(ROOT / "docs" / "formats" / "results.md", "`fit.json` (`myocal fit`)")


def test_the_format_reference_reader_sees_the_tables():
    keys = documented_keys(ROOT / "docs" / "formats" / "results.md", "`loop.json` (`myocal loop`)")
    assert {"baseline", "final", "steps", "effects_added", "rejected", "myocal_version", "wall_time_s"} <= keys


def _site_or_skip() -> Path:
    index = SITE / "index.html"
    sources = [p for d in ("docs", "examples") for p in (ROOT / d).rglob("*") if p.is_file()]
    newest = max(p.stat().st_mtime for p in sources)
    problem = ("the documentation is not built" if not index.is_file() else
               "the built documentation is older than docs/ or examples/" if index.stat().st_mtime < newest else None)
    if problem is None:
        return index
    if BUILT_BY_MAKE:
        pytest.fail(f"{problem}, although make test built it first")
    pytest.skip(f"{problem}: run make docs (make test does)")


def test_the_site_has_every_page_and_every_example_ran_with_its_figure():
    _site_or_skip()
    for page in ("guide/fit", "guide/uncertainty", "guide/loop", "guide/stretch", "guide/c_export", "guide/opensim",
                 "guide/cohorts", "formats/problem", "formats/subjects", "formats/results", "api", "architecture",
                 "api/myocal.isometric.identification", "api/myocal.muscle.hill"):
        assert (SITE / f"{page}.html").is_file(), page
    for name in EXAMPLES:
        html = (SITE / "auto_examples" / f"{name}.html").read_text()
        assert "sphx-glr-single-img" in html or "sphx-glr-multi-img" in html, f"{name} shows no figure"
        assert "Traceback" not in html, name
    # the generated parameter tables come from the model records
    assert "tendon_slack_length" in (SITE / "guide" / "model.html").read_text()


def test_the_site_renders_in_chromium(_chromium_browser):
    """Index, a guide page, an example and an API page open without console errors, with every image
    loaded and nothing fetched from the network (the site works offline, like report.html)."""
    _site_or_skip()
    for page in ("index", "guide/fit", "auto_examples/plot_02_loop_planted_effect", "api/myocal.isometric.identification"):
        errors, requests = [], []
        tab = _chromium_browser.new_page(viewport={"width": 1280, "height": 800})
        try:
            tab.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            tab.on("pageerror", lambda e: errors.append(str(e)))
            tab.on("request", lambda r: requests.append(r.url) if not r.url.startswith(("file:", "data:")) else None)
            tab.goto((SITE / f"{page}.html").as_uri(), wait_until="load")
            images = tab.evaluate("Array.from(document.images).map(i => ({src: i.src, ok: i.complete && i.naturalWidth > 0}))")
            title = tab.title()
            shots = ROOT / "build" / "browser"
            shots.mkdir(parents=True, exist_ok=True)
            tab.screenshot(path=str(shots / f"docs_{page.replace('/', '_')}.png"))
        finally:
            tab.close()
        assert errors == [] and requests == [], (page, errors, requests)
        assert all(i["ok"] for i in images), (page, images)
        assert "myocal" in title, (page, title)
    assert shutil.which("chromium") or shutil.which("chromium-browser")
