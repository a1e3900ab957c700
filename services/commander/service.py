"""The commander service: the :class:`~dagcraft.services.commander.driver.CommanderDriver`
on the Zenoh transport.

Reports from every sim worker go through a queue to one worker thread (so a slow backend
never blocks Zenoh's callback threads; the oracle answers in the callback); identical states
in a report are answered once, an LLM's in parts as they are decided; every answer and query
lands in the query log. In a Mixing run it turns each update's training stats into the
weights in force. A Control ALIAS renames targets in the prompt space.
"""

from __future__ import annotations

import logging
import threading

from dagcraft.bus import warn_once
from dagcraft.proto import pb
from dagcraft.service import Service, ServiceConfig, ServiceContext, run_service, service_entry
from dagcraft.services.commander.core import Backend
from dagcraft.services.commander.driver import CommanderDriver
from dagcraft.transport import ZenohTransport
from dagcraft.wiring import connect
from dagcraft.world import load_world

log = logging.getLogger("dagcraft.commander")


class CommanderService(Service):
    def __init__(self, cfg: ServiceConfig, ctx: ServiceContext, backend: Backend | None = None):
        self.cfg, self.ctx = cfg, ctx
        tc = cfg.train_config()
        spec = load_world(tc.world)
        bus = ZenohTransport(ctx, spec)
        self.driver = d = CommanderDriver(spec, tc, bus, backend=backend, counters=ctx.counters)
        ctx.control_handlers.append(self._on_control)
        connect(bus, commander=d)

    def _on_control(self, msg: pb.Control) -> None:
        if msg.command != pb.Control.COMMAND_ALIAS:
            return
        for target, display in msg.aliases.items():
            try:
                self.driver.set_alias(target, display)
            except ValueError as exc:
                self.ctx.count("rejected_aliases")
                warn_once(log, ("commander", "alias", target), "alias %s -> %s refused: %s",
                          target, display, exc)  # fmt: skip

    def run(self) -> None:
        self.ctx.state = pb.Heartbeat.STATE_RUNNING
        while not self.ctx.stop.is_set():
            self.driver.step(0.1)
            self.ctx.queue_depth = self.driver.reports.qsize()

    def close(self) -> None:
        self.driver.close()


def main(cfg: ServiceConfig, stop: threading.Event | None = None) -> int:
    return run_service("commander", cfg, CommanderService, stop)


if __name__ == "__main__":
    service_entry("commander", main, __doc__)
