"""The dashboard page in a real headless Chromium (Debian ``chromium``, driven by Playwright)
during a short in-process run: its charts get data points, the commander's decision log grows,
env 0's frame shows, the script raises nothing; a screenshot is saved (to the test's tmp dir and
to ``$DAGCRAFT_ARTIFACTS`` when set). Skipped when Chromium is not installed.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from test_metrics import live_run

from dagcraft.bus import wait_for
from dagcraft.services.monitor.dashboard import DashboardServer

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-background-networking",
                 "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run"]  # fmt: skip
CHARTS_WITH_DATA = ("completion", "reward", "kl", "td", "sps")  # HRL run: no Mixing Board weights

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).is_file(), reason="chromium is not installed (apt-get install chromium)"
)


def _points(page, chart: str) -> int:
    return int(page.get_attribute(f"#chart-{chart}", "data-points") or 0)


def test_dashboard_in_headless_chromium(tmp_path: Path, monkeypatch) -> None:
    sync_playwright = pytest.importorskip("playwright.sync_api").sync_playwright
    servers: list[DashboardServer] = []
    real_start = DashboardServer.start

    def spy_start(self, *args, **kwargs):  # the monitor's dashboard is on a free port: catch it
        servers.append(self)
        return real_start(self, *args, **kwargs)

    monkeypatch.setattr(DashboardServer, "start", spy_start)
    errors: list[str] = []
    shot = tmp_path / "dashboard.png"
    with live_run(tmp_path, monkeypatch, run_id="browser", dashboard_port=0) as run:
        assert wait_for(lambda: servers, 10.0), "the monitor started no dashboard"
        url = servers[0].url
        assert url.startswith("http://127.0.0.1:")
        run.wait_for_stats(1)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1500, "height": 1100})
                page.on("pageerror", lambda exc: errors.append(str(exc)))
                page.on("console", lambda m: m.type == "error" and errors.append(m.text))
                page.on("response", lambda r: r.ok or errors.append(f"{r.status} {r.url}"))
                page.goto(url, timeout=20_000)
                page.wait_for_function(
                    "() => Number(document.getElementById('chart-completion').dataset.points) > 0",
                    timeout=20_000,
                )
                for chart in CHARTS_WITH_DATA:
                    assert _points(page, chart) > 0, f"chart {chart} has no points"
                assert _points(page, "weights") == 0  # nothing published them: nothing drawn
                kl_before = _points(page, "kl")
                log_before = int(page.get_attribute("#decisions", "data-total"))
                assert log_before > 0 and page.locator("#decisions tr").count() > 0
                page.wait_for_function(
                    f"() => Number(document.getElementById('decisions').dataset.total) > "
                    f"{log_before} && Number(document.getElementById('chart-kl').dataset.points)"
                    f" > {kl_before}",
                    timeout=30_000,
                )  # the decision log grows and the next update lands in the KL chart
                page.wait_for_function(
                    "() => document.getElementById('frame').naturalWidth > 300", timeout=10_000
                )
                assert "oracle" in page.inner_text("#decisions")
                assert "learner" in page.inner_text("#services")
                page.screenshot(path=str(shot), full_page=True)
            finally:
                browser.close()
    assert not errors, errors
    assert shot.stat().st_size > 10_000
    artifacts = os.environ.get("DAGCRAFT_ARTIFACTS")
    if artifacts:
        Path(artifacts).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, Path(artifacts) / "dashboard.png")
