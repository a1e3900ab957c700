"""Faults: services killed with SIGKILL during a ``dagcraft up --restart on-failure`` run, and
a run directory that cannot be written.

The kill test (slow, ~1-2 min on 2 cores) kills the sim, the commander, the monitor and the
learner in turn, each once the previous one is back, and checks that the others kept running,
the launcher reported the loss and restarted it, and each came back the way it must:

* the sim re-joins and acts with the current policy (its heartbeat's policy version > 0),
* the commander answers again (assignments from the new process),
* the monitor opens a new MCAP segment (the killed one stays recoverable),
* the learner resumes from its checkpoint (``resumed at update N``) and the policy version
  line goes on from there (versions after the restart continue above N).

Everything is on 127.0.0.1 (the launcher's embedded router), bounded in time, and every process
of the run is stopped in teardown (by pid, found by the test's own run directory).
"""

from __future__ import annotations

import errno
import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from procs import reap

from dagcraft import topics
from dagcraft.bus import Bus, wait_for
from dagcraft.proto import pb

NUM_ENVS, NUM_STEPS = 16, 32
BATCH = NUM_ENVS * NUM_STEPS
SMALL = f"""\
name: small
mode: hrl
num_envs: {NUM_ENVS}
num_steps: {NUM_STEPS}
log_every: 1
checkpoint_every: 1
commander: {{backend: oracle}}
hrl: {{stale_steps: 20, cooldown: 5}}
"""
_UP_PID = re.compile(r"dagcraft\.launch: (\S+) is up \(pid (\d+)\)")
_ROUTER = re.compile(r"embedded Zenoh router on (tcp/127\.0\.0\.1:\d+)")


class Heartbeats:
    """The latest heartbeat of every service, by name."""

    def __init__(self, bus: Bus, run_id: str):
        self.latest: dict[str, pb.Heartbeat] = {}
        bus.subscribe(topics.HEARTBEAT.subscription(run_id), self._on)

    def _on(self, key: str, msg: pb.Heartbeat) -> None:
        self.latest[msg.service] = msg

    def new_pid(self, name: str, old: int) -> bool:
        hb = self.latest.get(name)
        return hb is not None and hb.pid != old and hb.state == pb.Heartbeat.STATE_RUNNING


@pytest.mark.slow
def test_each_service_killed_in_turn_comes_back(tmp_path: Path) -> None:
    config = tmp_path / "small.yaml"
    config.write_text(SMALL)
    run_dir, run_id = tmp_path / "run", "faults"
    cmd = [sys.executable, "-m", "dagcraft.cli", "up", "--config", str(config),
           "--total-steps", str(BATCH * 100_000), "--run-dir", str(run_dir), "--run-id", run_id,
           "--restart", "on-failure", "--commander-timeout-s", "5"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
    text = lambda: "".join(lines)  # noqa: E731
    try:
        assert wait_for(lambda: "sim-0 is up (pid" in text(), 90.0, 0.1), text()[-3000:]
        pids = {k: int(v) for k, v in _UP_PID.findall(text())}
        with Bus.connect(_ROUTER.search(text()).group(1), name="observer") as bus:
            hbs = Heartbeats(bus, run_id)
            answers: list[pb.OptionAssignment] = []
            bus.subscribe(topics.ASSIGNMENT.subscription(run_id), lambda k, m: answers.append(m))
            stats: list[pb.TrainingStats] = []
            bus.subscribe(topics.STATS.key(run_id), lambda k, m: stats.append(m))
            assert wait_for(lambda: len(stats) >= 2, 60.0, 0.1), "no training"
            names = ("sim-0", "commander", "learner", "monitor")
            assert wait_for(lambda: all(n in hbs.latest for n in names), 10.0, 0.1)
            for name in ("sim-0", "commander", "monitor", "learner"):
                old = hbs.latest[name].pid
                n_kill = len(stats)
                os.kill(old, signal.SIGKILL)
                assert wait_for(lambda n=name: f"{n} exited with -9; restarting it" in text(),
                                30.0, 0.1), text()[-3000:]  # fmt: skip
                # the others kept running meanwhile (same pids, still heartbeating)
                for other in ("sim-0", "commander", "learner", "monitor"):
                    if other != name:
                        assert hbs.latest[other].pid != old
                assert wait_for(lambda n=name, o=old: hbs.new_pid(n, o), 90.0, 0.1), name
                if name == "sim-0":  # fetched the current policy
                    assert wait_for(lambda: hbs.latest["sim-0"].policy_version > 0, 30.0, 0.1)
                if name == "commander":  # answers again, from the new process
                    n_before = len(answers)
                    assert wait_for(lambda n0=n_before: len(answers) > n0 + 2, 60.0, 0.1)
                if name == "monitor":
                    assert wait_for(lambda: (run_dir / "segment-001.mcap").exists(), 30.0, 0.1)
                if name == "learner":
                    assert wait_for(lambda: "resumed at update" in text(), 60.0, 0.1)
                    resumed = int(re.search(r"resumed at update (\d+)", text()).group(1))
                    assert wait_for(lambda k=n_kill: len(stats) > k + 2, 60.0, 0.1)
                    after = [s.policy_version for s in stats[n_kill:]]
                    # a stat the old learner sent just before the kill can arrive after
                    # n_kill was read (seen on a loaded host): it is at most the checkpoint's
                    new = [v for v in after if v > resumed]
                    assert after == sorted(after) and new[0] == resumed + 1, (resumed, after)
                    assert len(after) - len(new) <= 1, (resumed, after)
            assert proc.poll() is None  # the run is still going
    finally:
        reap(proc, run_dir, grace_s=30)
    assert "Traceback" not in text(), text()[-3000:]
    assert pids["learner"] != hbs.latest["learner"].pid


def test_an_unwritable_run_directory_is_a_clear_error(tmp_path: Path) -> None:
    """A run directory under a file (root ignores chmod): the learner fails at start with an
    error naming the path, before any training."""
    from dagcraft.service import ServiceConfig
    from dagcraft.services.learner import service as learner_svc

    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    cfg = ServiceConfig(run_dir=str(blocker / "run"))
    with pytest.raises(OSError, match=r"Not a directory|File exists") as info:
        learner_svc.main(cfg, threading.Event())
    assert str(blocker) in str(info.value)


def test_disk_full_on_checkpoint_keeps_the_last_good_one(tmp_path: Path, monkeypatch) -> None:
    """ENOSPC while writing a checkpoint: the error propagates (no silent loss) and the previous
    checkpoint is intact (it is replaced only once the new file is complete)."""
    import torch

    from dagcraft.config import TrainConfig
    from dagcraft.services.learner.driver import LearnerDriver
    from dagcraft.transport import LocalTransport
    from dagcraft.world import load_world

    spec = load_world()
    svc = LearnerDriver(spec, TrainConfig(), LocalTransport(spec), run_dir=tmp_path)
    svc.env_steps = 123
    svc.save()
    good = svc.checkpoint_path.read_bytes()
    real_save = torch.save

    def full(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        raise OSError(errno.ENOSPC, "No space left on device", str(f))

    monkeypatch.setattr(torch, "save", full)
    svc.env_steps = 456
    with pytest.raises(OSError, match="No space left") as info:
        svc.save()
    assert info.value.errno == errno.ENOSPC
    assert svc.checkpoint_path.read_bytes() == good
