"""``report.html``: one self-contained page per run, checked as a file and rendered in headless
Chromium (screenshot not blank, every image loaded, no console error)."""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from convoy_runtime.tools.report import report_recording, write_report_html
from tests.browser import Browser, chromium_path, looks_blank
from tests.integration.test_report import _synthetic
from tests.operator_run import shared_live_run

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    exe = chromium_path()
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is missing on CI: .ci/run installs the Debian package")
        pytest.skip("chromium is not installed (Debian: apt-get install chromium; CI installs it)")
    with Browser(exe) as b:
        yield b


@pytest.fixture(scope="module")
def recording_page(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("page")
    mcap = root / "synthetic.mcap"
    _synthetic(mcap)
    result = report_recording(mcap, root / "report")
    return result.html_path


def test_the_page_is_self_contained(recording_page: Path) -> None:
    page = recording_page.read_text()
    assert page.startswith("<!DOCTYPE html>")
    # Every figure is inside the page; nothing is fetched from anywhere.
    sources = re.findall(r'<img src="([^"]*)"', page)
    assert len(sources) == 4
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    assert not re.search(r"(src|href)=\"(https?:|//)", page)
    assert "<script" not in page and "<link" not in page
    # The per-robot table, and links to the recording and the JSON report, relative to the page.
    for rid in ("a", "b", "c"):
        assert f"<td>{rid}</td>" in page
    assert 'href="../synthetic.mcap"' not in page  # outside the folder: an absolute file: URI
    assert (recording_page.parent.parent / "synthetic.mcap").resolve().as_uri() in page
    assert 'href="report.json"' in page


def test_settings_config_files_and_extra_fields_are_tables(tmp_path: Path) -> None:
    (tmp_path / "r1.toml").write_text('robot_id = "r1"\n[control]\ndelay_s = 3.0\n')
    (tmp_path / "run.mcap").write_bytes(b"x" * 10)
    report = {"robots": [{"id": "r0", "role": "leader", "index": 0, "cross_track_rms_m": 0.0,
                          "min_gap_m": None, "distance_m": 5.3}],
              "collisions": 0, "duration_s": 61.0, "controller": "default",
              "goal_events": [{"goal": "A", "state": "reached", "reason": ""}],
              "map_distance_errors": {"L1": {"true_m": 2.05, "measured_m": 1.98}},
              "mapper": {"scans_processed": 400}}
    page = write_report_html(report, tmp_path / "report.html", title="run <1>",
                             settings={"delay_s": 3.0}, config_files=[tmp_path / "r1.toml"],
                             links={"recording (MCAP)": tmp_path / "run.mcap",
                                    "bag": tmp_path / "absent"}).read_text()
    assert "<title>run &lt;1&gt;</title>" in page
    assert 'href="run.mcap"' in page and "absent" not in page  # missing files are left out
    assert "<summary>r1.toml</summary>" in page and "delay_s = 3.0" in page
    assert "<h2>goal events</h2>" in page and "<td>reached</td>" in page
    assert "<td>L1</td>" in page and '<td class="num">1.98</td>' in page
    assert "<h2>mapper</h2>" in page and '<td class="num">400</td>' in page
    assert '<td class="num">–</td>' in page  # None reads as a dash


@pytest.mark.timeout(90)
def test_the_report_page_renders_in_chromium(browser: Browser, recording_page: Path) -> None:
    rendered = browser.render(recording_page.as_uri())
    (recording_page.parent / "screenshot.png").write_bytes(rendered.screenshot_png)
    assert rendered.screenshot_png.startswith(PNG)
    assert not looks_blank(rendered.screenshot_png)
    assert len(rendered.images) == 4
    assert rendered.broken_images == []
    assert rendered.errors == []
    assert rendered.text_length > 200


@pytest.mark.timeout(90)
def test_the_render_check_sees_broken_images_and_errors(browser: Browser,
                                                        tmp_path: Path) -> None:
    # The checks above can fail: a page with a broken image and a script error is caught.
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><body><p>x</p><img src="data:image/png;base64,AAAA">'
                    '<img src="missing.png"><script>console.error("boom")</script></body></html>')
    rendered = browser.render(page.as_uri())
    assert len(rendered.broken_images) == 2
    assert any("boom" in e for e in rendered.errors)
    assert any("missing.png" in e for e in rendered.errors)
    assert looks_blank(browser.render("about:blank").screenshot_png)


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_the_demo_page_renders_in_chromium(browser: Browser,
                                          tmp_path_factory: pytest.TempPathFactory) -> None:
    run = shared_live_run(Path(tmp_path_factory.getbasetemp()) / "operator-run")
    page = run.out_dir / "report.html"
    text = page.read_text()
    for name in ("r0.toml", "world.toml"):  # every process's config file
        assert f"<summary>{name}</summary>" in text
    assert 'href="run.mcap"' in text
    rendered = browser.render(page.as_uri())
    assert not looks_blank(rendered.screenshot_png)
    assert len(rendered.images) == 2  # trajectories.png, last_robot_speed.png
    assert rendered.broken_images == [] and rendered.errors == []
