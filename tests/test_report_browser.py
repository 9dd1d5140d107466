"""The HTML dashboard as headless Chromium renders it: cells with the numbers, every image decoded, a non-blank page,
a first screen (1280 x 800) that shows the status and the verdicts, and nothing wider than the window.

Needs /usr/bin/chromium (Debian: ``apt-get install -y chromium``); run with ``pytest -m browser``.
"""

from __future__ import annotations

import json
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from romnistereo.report.cli import build_report

from test_report import make_ablation, make_main, make_run

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
         # Let the load event and its script run before the DOM is dumped.
         "--virtual-time-budget=5000"]


class _Cells(HTMLParser):
    """Collects <body> attributes and the text of every <td> with its data-* attributes."""

    def __init__(self) -> None:
        super().__init__()
        self.body: dict[str, str] = {}
        self.cells: list[tuple[dict[str, str], str]] = []
        self._td: dict[str, str] | None = None
        self._text: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "body":
            self.body = {k: v or "" for k, v in attrs}
        elif tag == "td":
            self._td, self._text = {k: v or "" for k, v in attrs}, []

    def handle_data(self, data: str) -> None:
        if self._td is not None:
            self._text.append(data)

    def handle_endtag(self, tag: str) -> None:
        if tag == "td" and self._td is not None:
            self.cells.append((self._td, "".join(self._text).strip()))
            self._td = None

    def cell(self, table: str, row: str, kind: str, col: str) -> str:
        for attrs, text in self.cells:
            if (attrs.get("data-table"), attrs.get("data-row"), attrs.get("data-kind"), attrs.get("data-col")) == \
                    (table, row, kind, col):
                return text
        raise KeyError((table, row, kind, col))


def chromium(page: Path, profile: Path, *args: str) -> subprocess.CompletedProcess[str]:
    if not CHROMIUM.is_file():
        pytest.skip("headless Chromium not installed (/usr/bin/chromium; Debian: apt-get install -y chromium)")
    return subprocess.run([str(CHROMIUM), *FLAGS, f"--user-data-dir={profile}", *args, page.as_uri()],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture
def dashboard(tmp_path: Path) -> Path:
    make_ablation(tmp_path / "runs")
    make_main(tmp_path / "runs")
    build_report([tmp_path / "runs"], tmp_path / "report")
    return tmp_path / "report" / "index.html"


def test_rendered_dashboard_shows_numbers_and_images(dashboard: Path, tmp_path: Path) -> None:
    proc = chromium(dashboard, tmp_path / "profile", "--dump-dom")
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = _Cells()
    dom.feed(proc.stdout)
    # The inline script ran after load and found every image decoded (5 ablation rows x 1 dataset).
    assert dom.body.get("data-rendered") == "true", dom.body
    loaded, total = (int(x) for x in dom.body["data-images-loaded"].split("/"))
    assert total == 5 and loaded == total
    assert dom.cell("ablation", "full", "paper", "omnithings/>1") == "35.61"
    assert dom.cell("ablation", "full", "ours", "omnithings/>1") == "505.00 (n=2)"
    assert dom.cell("ablation", "full", "diff", "omnithings/>1") == f"{505.0 - 35.61:+.2f}"
    assert dom.cell("main", "C32-finetune", "ours", "sunset/RMS") == "4044.00"
    assert dom.cell("main", "C32-finetune", "paper", "sunset/RMS") == "1.61"
    assert dom.cell("main", "C32-pretrain", "paper", "runtime") == "0.21 s (NVIDIA GTX 1080 Ti)"
    statuses = [text for attrs, text in dom.cells if attrs.get("class", "").startswith("status-")]
    assert statuses.count("failed") == 1 and statuses.count("unfinished") == 1


def test_screenshot_is_not_blank(dashboard: Path, tmp_path: Path) -> None:
    import cv2
    import numpy as np

    shot = tmp_path / "shot.png"
    proc = chromium(dashboard, tmp_path / "profile", "--window-size=1280,8000", f"--screenshot={shot}")
    assert proc.returncode == 0 and shot.is_file(), proc.stderr[-2000:]
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (8000, 1280)
    ink = (image.min(axis=2) < 200).mean()  # share of non-white pixels: text, table lines, figures
    assert 0.01 < ink < 0.9, ink
    # The embedded figures' orange (BGR 0,128,255) shows on screen, so the images were painted, not just decoded.
    orange = np.all(np.abs(image.astype(int) - (0, 128, 255)) < 40, axis=2).sum()
    assert orange > 50, orange


def test_statistics_and_overlaid_curves_render(tmp_path: Path) -> None:
    from test_report_stats import make_seeds

    build_report([make_seeds(tmp_path / "runs")], tmp_path / "report")
    proc = chromium(tmp_path / "report" / "index.html", tmp_path / "profile", "--dump-dom")
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = _Cells()
    dom.feed(proc.stdout)
    # Every SVG chart (3 overlays + per-run curves) was laid out with a size and has lines in it.
    drawn, total = (int(x) for x in dom.body["data-charts-drawn"].split("/"))
    assert total >= 3 and drawn == total, dom.body
    stats = dom.cell("stats", "no_grid_embedding", "stats", "omnithings/>1")
    assert stats.startswith("4.00 ± 2.00 (n=3)") and stats.endswith("against the paper (Holm: against the paper)"), stats
    assert dom.cell("stats", "tau", "tau", "omnithings/>1") == "τ = +0.40 (5 rows, p = 0.48)"
    assert dom.cell("ablation", "interleaving", "deviations", "deviations") == "synthetic data; 2 epochs instead of 30"


def _layout(proc: subprocess.CompletedProcess[str]) -> tuple[_Cells, dict]:
    """The dumped DOM's cells and the layout its script measured after load (viewport, widths, page boxes)."""
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = _Cells()
    dom.feed(proc.stdout)
    assert dom.body.get("data-rendered") == "true", dom.body
    return dom, json.loads(dom.body["data-layout"])


def test_first_screen_shows_status_and_verdicts(tmp_path: Path) -> None:
    from test_report_stats import make_seeds

    root = make_seeds(tmp_path / "runs")  # an ablation only: Table IV has no runs
    make_run(root, "ablation/multirun/t/late", "full", seed=3, epochs_done=1)  # unfinished
    build_report([root], tmp_path / "report")
    dom, layout = _layout(chromium(tmp_path / "report" / "index.html", tmp_path / "profile",
                                   "--window-size=1280,800", "--dump-dom"))
    width, height = layout["viewport"]
    assert width == 1280 and 600 <= height <= 800, layout["viewport"]
    boxes = layout["boxes"]
    # The status and the whole verdict table lie within the first screen.
    assert 0 < boxes["status"]["height"] and boxes["status"]["bottom"] <= height, boxes["status"]
    assert 0 < boxes["verdicts-table"]["height"] and boxes["verdicts-table"]["bottom"] <= height, boxes
    assert dom.cell("verdicts", "all_weighting", "verdict", "omnithings/MAE") == "not resolved"
    assert dom.cell("verdicts", "interleaving", "diff", "omnithings/MAE") == "+1.00"
    assert dom.cell("verdicts", "interleaving", "seeds", "omnithings/MAE") == "3 / 3"
    # Table IV is folded to its one-line summary and its table hidden; Table III is shown.
    assert 0 < boxes["fold-main"]["height"] < 40 and boxes["fold-main"]["visible"], boxes["fold-main"]
    assert not boxes["table-main-0"]["visible"] and not boxes["table-main-1"]["visible"]
    assert boxes["table-ablation-0"]["visible"] and boxes["table-ablation-0"]["height"] > 100
    assert layout["scrollWidth"] <= layout["clientWidth"], layout


def test_wide_tables_and_figures_stay_within_the_window(dashboard: Path, tmp_path: Path) -> None:
    dom, layout = _layout(chromium(dashboard, tmp_path / "profile", "--window-size=1280,800", "--dump-dom"))
    # No horizontal scrolling of the document (the widest tables scroll inside their own box).
    assert layout["scrollWidth"] <= layout["clientWidth"] <= 1280, layout
    boxes = layout["boxes"]
    qual = boxes["qual-ablation"]
    assert qual["height"] > 0 and qual["right"] <= layout["clientWidth"], qual
    assert boxes["runs"]["height"] > 0
    # The main table's rows without runs are folded under the rows with runs.
    assert boxes["table-main-0"]["visible"] and not boxes["table-main-0-empty"]["visible"]
    assert 0 < boxes["fold-main-rows"]["height"] < 40
    assert boxes["status"]["bottom"] <= layout["viewport"][1]
