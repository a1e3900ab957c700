"""The learner service: the :class:`~dagcraft.services.learner.driver.LearnerDriver` on the
Zenoh transport. MAPPO over rollouts that arrive on the bus.

It publishes the world spec and the current policy weights (again every few seconds while it
waits, so a sim that joins late gets them), waits for one rollout from every sim worker,
updates, publishes the new weights (version + 1) and the training stats, checkpoints, and
when the run is over (env-step budget or ``stop_at_goal_rate``) publishes STOP and exits 0.
"""

from __future__ import annotations

import logging
import os
import threading

import torch

from dagcraft.proto import pb
from dagcraft.service import Service, ServiceConfig, ServiceContext, run_service, service_entry
from dagcraft.services.learner.driver import LearnerDriver
from dagcraft.transport import ZenohTransport
from dagcraft.wiring import connect
from dagcraft.world import load_world

log = logging.getLogger("dagcraft.learner")

#: Updates whose stats the service keeps in memory (they are in stats.jsonl and on the STATS
#: topic): an unbounded history grew the learner ~31 MiB an hour (docs/reliability.md).
HISTORY_LIMIT = 100


def learner_threads(cfg: ServiceConfig) -> int:
    """``--learner-threads``, else the cores left after one per sim worker (1 when
    ``--deterministic``: a run must not depend on the machine's core count)."""
    if cfg.deterministic:
        return 1
    return cfg.learner_threads or max(1, (os.cpu_count() or 2) - cfg.sim_workers)


class LearnerService(Service):
    def __init__(self, cfg: ServiceConfig, ctx: ServiceContext):
        self.cfg, self.ctx = cfg, ctx
        tc = cfg.train_config()
        spec = load_world(tc.world)
        torch.set_num_threads(learner_threads(cfg))
        bus = ZenohTransport(ctx, spec)
        self.driver = d = LearnerDriver(spec, tc, bus, workers=cfg.sim_workers, run_dir=cfg.directory,
                                        tensorboard=cfg.tensorboard, counters=ctx.counters,
                                        history_limit=HISTORY_LIMIT)  # fmt: skip
        self.resume = cfg.resume
        connect(bus, learner=d)

    def run(self) -> None:
        ctx, d = self.ctx, self.driver
        d.start(resume=self.resume)
        ctx.policy_version = d.learner.version
        ctx.state = pb.Heartbeat.STATE_RUNNING
        try:
            while not ctx.stop.is_set() and not d.done:
                ctx.queue_depth = d.queued
                if d.step(ctx.stop) is not None:
                    ctx.policy_version = d.learner.version
        finally:
            d.finish()


def main(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    cfg.directory.mkdir(parents=True, exist_ok=True)
    return run_service("learner", cfg, LearnerService, stop)


if __name__ == "__main__":
    service_entry("learner", main, __doc__)
