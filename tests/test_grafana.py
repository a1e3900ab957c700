"""Grafana provisioning (grafana/): the datasource and dashboard provider agree with the compose
file, and every PromQL expression of the dashboard names a metric the services expose: the names
come from the /metrics output of a real short in-process run (parsed by prometheus-client)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families
from test_metrics import SERVICES, live_run, scrape

ROOT = Path(__file__).resolve().parent.parent
GRAFANA = ROOT / "grafana"
DASHBOARD = GRAFANA / "dashboards" / "dagcraft.json"
PROMQL_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "and", "or",
                   "unless", "bool", "offset"}  # fmt: skip
# what an HRL run with the oracle commander never publishes: declared, but without samples
NOT_IN_AN_HRL_RUN = {"dagcraft_commander_weight", "dagcraft_bus_rejected_messages_total"}


def expressions() -> list[str]:
    panels = json.loads(DASHBOARD.read_text())["panels"]
    return [t["expr"] for p in panels for t in p["targets"]]


def metric_names(expr: str) -> set[str]:
    """The metric names of a PromQL expression (not its functions, keywords or labels)."""
    e = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)  # string literals
    e = re.sub(r"\{[^}]*\}", "", e)  # label matchers
    e = re.sub(r"\[[^\]]*\]", "", e)  # range selectors ($__rate_interval, 5m)
    e = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", "", e)
    names = set()
    for m in re.finditer(r"(?<![\w.])[A-Za-z_:][A-Za-z0-9_:]*", e):
        if m.group() in PROMQL_KEYWORDS or e[m.end() :].lstrip().startswith("("):
            continue  # a keyword or a function call
        names.add(m.group())
    return names


def test_metric_name_extraction() -> None:
    expr = ('histogram_quantile(0.95, sum by (le, backend) (rate(x_seconds_bucket{job="a"}'
            '[$__rate_interval]))) / scalar(sum without (b) (y_total)) and on (c) z')  # fmt: skip
    assert metric_names(expr) == {"x_seconds_bucket", "y_total", "z"}


@pytest.fixture(scope="module")
def exposed(tmp_path_factory: pytest.TempPathFactory) -> tuple[set[str], set[str]]:
    """(every metric name the services expose, those with samples) during a short run."""
    tmp = tmp_path_factory.mktemp("grafana")
    with pytest.MonkeyPatch.context() as mp, live_run(tmp, mp, run_id="grafana") as run:
        run.wait_for_stats(1)
        texts = [scrape(run.metrics[s]) for s in SERVICES]
    names, sampled = set(), set()
    for text in texts:
        for fam in text_string_to_metric_families(text):
            sampled |= {s.name for s in fam.samples}
            if fam.type == "counter":
                names.add(fam.name + "_total")
            elif fam.type == "histogram":
                names |= {fam.name + suffix for suffix in ("_bucket", "_count", "_sum")}
            else:
                names.add(fam.name)
    return names | sampled, sampled


def test_every_expression_names_an_exposed_metric(exposed) -> None:
    names, sampled = exposed
    used = set()
    for expr in expressions():
        found = metric_names(expr)
        assert found, f"no metric in {expr!r}"
        assert all(n.startswith("dagcraft_") for n in found), expr
        missing = found - names
        assert not missing, f"{expr!r} names {missing}, which no service exposes"
        used |= found
    assert used - sampled <= NOT_IN_AN_HRL_RUN, used - sampled


def test_dashboard_has_the_panels_of_the_web_page() -> None:
    panels = json.loads(DASHBOARD.read_text())["panels"]
    exprs = " ".join(expressions())
    for metric in (
        "dagcraft_learner_subtask_completion_ratio",
        "dagcraft_commander_weight",
        "dagcraft_learner_approx_kl_max",
        "dagcraft_learner_td_error_variance",
        "dagcraft_learner_episode_return_mean",
        "dagcraft_commander_option_assignments",
        "dagcraft_commander_query_latency_seconds_bucket",
        "dagcraft_bus_published_messages_total",
        "dagcraft_monitor_mcap_written_bytes",
    ):
        assert metric in exprs, metric  # fmt: skip
    kl = next(p for p in panels if "dagcraft_learner_approx_kl_max" in json.dumps(p["targets"]))
    steps = kl["fieldConfig"]["defaults"]["thresholds"]["steps"]
    assert any(s["value"] == 0.015 for s in steps), "the KL panel draws the 0.015 target"
    ids = [p["id"] for p in panels]
    assert len(ids) == len(set(ids))
    assert json.loads(DASHBOARD.read_text())["uid"] == "dagcraft"


def test_provisioning_matches_compose() -> None:
    ds = yaml.safe_load((GRAFANA / "provisioning/datasources/prometheus.yml").read_text())
    (source,) = ds["datasources"]
    assert source["type"] == "prometheus" and source["url"] == "http://prometheus:9090"
    for panel in json.loads(DASHBOARD.read_text())["panels"]:
        assert panel["datasource"]["uid"] == source["uid"], panel["title"]
        assert all(t["datasource"]["uid"] == source["uid"] for t in panel["targets"])
    provider = yaml.safe_load((GRAFANA / "provisioning/dashboards/dagcraft.yml").read_text())
    path = provider["providers"][0]["options"]["path"]
    grafana = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]["grafana"]
    assert f"./grafana/dashboards:{path}:ro" in grafana["volumes"]
    assert "./grafana/provisioning:/etc/grafana/provisioning:ro" in grafana["volumes"]
