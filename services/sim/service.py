"""The sim service: one shard of environments (``--worker i`` of ``--sim-workers N``), the
:class:`~dagcraft.services.sim.driver.SimDriver` on the Zenoh transport.

Loop: wait for policy weights; collect a rollout (publishing inventory reports for envs that
need new options and applying the assignments that come back, the waiting envs paused);
publish the rollout, its finished episodes and env 0's frames; repeat, never running more
than ``max_policy_lag`` policy versions ahead of the learner.
"""

from __future__ import annotations

import logging
import threading

import torch

from dagcraft.proto import pb
from dagcraft.service import Service, ServiceConfig, ServiceContext, run_service, service_entry
from dagcraft.services.sim.driver import SimDriver
from dagcraft.transport import ZenohTransport
from dagcraft.wiring import connect
from dagcraft.world import load_world

log = logging.getLogger("dagcraft.sim")


class SimService(Service):
    def __init__(self, cfg: ServiceConfig, ctx: ServiceContext):
        self.cfg, self.ctx = cfg, ctx
        tc = cfg.train_config()
        spec = load_world(tc.world)
        # one thread: the actor's forward pass on ~128x2 observations gains nothing from more,
        # and the learner's threads need the other cores
        torch.set_num_threads(1)
        bus = ZenohTransport(ctx, spec)
        self.driver = d = SimDriver(
            spec, tc, bus, worker=cfg.worker, workers=cfg.sim_workers,
            max_policy_lag=0 if cfg.deterministic else cfg.max_policy_lag,
            commander_timeout_s=cfg.commander_timeout_s, sync_answers=cfg.deterministic,
            counters=ctx.counters,
        )  # fmt: skip
        connect(bus, sims=[d])

    def run(self) -> None:
        ctx, d = self.ctx, self.driver
        log.info("worker %d: envs %d..%d of %d; waiting for policy weights", self.cfg.worker,
                 d.env_offset, d.env_offset + d.num_envs - 1, d.cfg.num_envs)  # fmt: skip
        while not ctx.stop.is_set() and not d.have_policy:
            d.wait_ready(ctx.stop, 0.1)
        ctx.state = pb.Heartbeat.STATE_RUNNING
        resynced = d.resynced
        while not ctx.stop.is_set():
            if not d.wait_ready(ctx.stop, 0.1):
                continue
            if d.resynced != resynced:
                resynced = d.resynced
                log.info("learner restarted: re-joining at policy v%d", d.newest_policy_version)
            ro = d.step()
            ctx.policy_version = d.worker.policy_version
            if d.sent % 10 == 0:
                log.info("rollout %d: %d of %d env steps real, %.3fs collecting, policy v%d",
                         d.sent, ro.real_steps(), ro.masks.size, ro.collect_s, ro.policy_version)  # fmt: skip


def main(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    return run_service(f"sim-{cfg.worker}", cfg, SimService, stop)


if __name__ == "__main__":
    service_entry("sim", main, __doc__)
