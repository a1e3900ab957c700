"""`dagcraft bench chaos`: a short schedule (slow, ~1.5 min on 2 cores): every kind of victim
(the sim, the commander, the router, the commander and the learner at once, the monitor)
SIGKILLed during one `dagcraft up --restart on-failure` run on an external router, on
127.0.0.1 only. The run must finish its budget, the learner resume from its checkpoint, the
router outages be noted in the recording, and the messages lost stay a small fraction."""

from __future__ import annotations

import json
import re

import pytest

from dagcraft.chaos import chaos, schedule, work_redone

SEED, MINUTES, EVERY_S = 11, 0.75, 10.0


def test_the_schedule_is_seeded_and_covers_every_victim() -> None:
    victims = ["monitor", "commander", "learner", "sim-0", "router"]
    plan = schedule(SEED, MINUTES, EVERY_S, victims)
    assert plan == schedule(SEED, MINUTES, EVERY_S, victims)
    assert plan != schedule(SEED + 1, MINUTES, EVERY_S, victims)
    assert {v for _, names in plan for v in names} == set(victims)
    assert any(len(names) == 2 for _, names in plan)  # several at once too


def test_work_redone_after_restarts(tmp_path) -> None:
    """A learner killed before its first checkpoint starts afresh (30 updates redone); one
    killed at update 60 resumes from the checkpoint of update 50 (10 redone)."""
    rows = [*range(1, 31), *range(1, 61), *range(51, 81)]
    (tmp_path / "stats.jsonl").write_text(
        "".join(json.dumps({"update": u, "env_steps": 100 * u}) + "\n" for u in rows)
    )
    log = "learner: resumed at update 50 (policy version 50, 5000 env steps) from x\n"
    r = work_redone(tmp_path / "stats.jsonl", log)
    assert r == {"resumes": 1, "updates_lost": 40, "env_steps_repeated": 4000, "updates": 80,
                 "env_steps": 8000}  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("bus_mode", ["client", "peer"])
def test_a_short_chaos_run_finishes(tmp_path, bus_mode) -> None:
    """The kills wait for their share of the budget (``by_progress``), so a fast host that
    trains 1.5M steps before the schedule's last second still gets every kill. In peer mode
    the services talk directly, the router only introduces them: a service restarted while
    the router is up finds the others again through it."""
    r = chaos(MINUTES, SEED, every_s=EVERY_S, total_steps=1_500_000, run_dir=tmp_path / "run",
              log_file=str(tmp_path / "stack.log"), by_progress=True, bus_mode=bus_mode)  # fmt: skip
    log = (tmp_path / "stack.log").read_text()
    modes = re.findall(r" (\S+): on the bus in (\w+) mode", log)
    # every service's start, each restart too, opened its bus in the run's mode
    assert {m for _, m in modes} == {bus_mode}, modes
    assert len(modes) >= 4 + r["restarts_logged"], (modes, r["restarts_logged"])
    assert r["finished"], (r, log[-3000:])
    killed = [v for k in r["kills"] for v in k["killed"]]
    assert {"sim-0", "commander", "router", "learner", "monitor"} <= set(killed), r["kills"]
    assert r["resumes"] >= 1  # the learner came back from its checkpoint
    assert r["env_steps"] >= 1_500_000
    assert r["recording_gaps_noted"] >= 1  # the router outages
    assert r["segments"] >= 2 and r["segments_recovered"] >= 1  # the monitor's kill
    assert r["tracebacks"] == 0, log[-3000:]
    assert r["published_total"] > 1000
    assert r["lost_total"] <= 0.1 * r["published_total"], r["messages"]
