"""A real Prometheus server (Debian package ``prometheus``) on 127.0.0.1 scrapes the services of a
short in-process run every second; its HTTP API (``/api/v1/query``) then answers with the runs'
metrics. Bounded: the server gets 40 s to show them and is killed at the end. Skipped when the
``prometheus`` binary is not installed.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
import yaml
from test_metrics import SERVICES, live_run

PROMETHEUS = shutil.which("prometheus") or "/usr/bin/prometheus"

pytestmark = pytest.mark.skipif(
    not Path(PROMETHEUS).is_file(),
    reason="prometheus is not installed (apt-get install prometheus)",
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(metrics_urls: dict[str, str]) -> dict:
    """One job per service, as in prometheus/prometheus.yml, scraping every second."""
    return {
        "global": {"scrape_interval": "1s", "evaluation_interval": "1s"},
        "scrape_configs": [
            {"job_name": name, "metrics_path": urlsplit(url).path,
             "static_configs": [{"targets": [urlsplit(url).netloc]}]}
            for name, url in sorted(metrics_urls.items()) if name in SERVICES
        ],
    }  # fmt: skip


def _query(client: httpx.Client, expr: str) -> dict[str, float]:
    """``{job: value}`` of an instant query (empty while Prometheus has nothing)."""
    try:
        resp = client.get("/api/v1/query", params={"query": expr})
    except httpx.TransportError:  # not listening yet
        return {}
    if resp.status_code == 503:  # listening, still starting ("Service Unavailable", not JSON)
        return {}
    body = resp.json()
    assert body["status"] == "success", body
    return {r["metric"].get("job", ""): float(r["value"][1]) for r in body["data"]["result"]}


def test_prometheus_scrapes_a_run(tmp_path: Path, monkeypatch) -> None:
    port = _free_port()
    with live_run(tmp_path, monkeypatch, run_id="prom") as run:
        config = tmp_path / "prometheus.yml"
        config.write_text(yaml.safe_dump(_config(run.metrics)))
        check = subprocess.run([shutil.which("promtool") or "promtool", "check", "config",
                                str(config)], capture_output=True, text=True, timeout=30,
                               check=False)  # fmt: skip
        assert check.returncode == 0, check.stdout + check.stderr
        server = subprocess.Popen(
            [PROMETHEUS, f"--config.file={config}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
             f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            wanted = {
                "up": lambda r: all(r.get(s) == 1 for s in SERVICES),
                "dagcraft_learner_updates_total": lambda r: r.get("learner", 0) >= 1,
                "dagcraft_sim_env_steps_total": lambda r: r.get("sim-0", 0) > 0,
                "dagcraft_commander_queries_total": lambda r: r.get("commander", 0) > 0,
                'dagcraft_bus_received_messages_total{topic="heartbeat"}':
                    lambda r: r.get("monitor", 0) > 0,
                # several scrapes, and the run moved between them
                "count_over_time(dagcraft_sim_env_steps_total[1m])": lambda r: r.get("sim-0", 0) >= 2,
                "increase(dagcraft_learner_env_steps_total[1m])": lambda r: r.get("learner", 0) > 0,
            }  # fmt: skip
            results: dict[str, dict[str, float]] = {}
            deadline = time.monotonic() + 40
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as client:
                while time.monotonic() < deadline and server.poll() is None:
                    results = {expr: _query(client, expr) for expr in wanted}
                    if all(ok(results[expr]) for expr, ok in wanted.items()):
                        break
                    time.sleep(0.5)
                assert server.poll() is None, f"prometheus exited: {server.stderr.read()}"
                for expr, ok in wanted.items():
                    assert ok(results[expr]), f"{expr}: {results[expr]}"
        finally:
            server.terminate()
            try:
                server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()
