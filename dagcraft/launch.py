"""The one place the services are wired: as OS processes (``dagcraft up``) or as threads of one
process (``run_in_process``, for tests). Both start an embedded Zenoh router unless told to
join an external one, then the monitor (so it records everything), the commander, the learner
and the sim workers, each started once the previous one's first heartbeat says it is ready.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass

from dagcraft import topics
from dagcraft.bus import Bus, Router
from dagcraft.config import CHECKPOINT
from dagcraft.proto import pb
from dagcraft.service import (
    ROUTER_GONE,
    TOKEN_ENV,
    ServiceConfig,
    control_token,
    open_bus,
    resolve_bus_mode,
    service_argv,
)

log = logging.getLogger("dagcraft.launch")

SERVICES = ("monitor", "commander", "learner", "sim")


@dataclass
class Member:
    """One service of a run: its heartbeat name and its ``python -m`` module."""

    name: str
    module: str
    args: list[str]


MODULES = {"monitor": "dagcraft.services.monitor.service",
           "commander": "dagcraft.services.commander.service",
           "learner": "dagcraft.services.learner.service", "sim": "dagcraft.services.sim.service"}  # fmt: skip


def members(cfg: ServiceConfig) -> list[Member]:
    """Every service of the run with its command line: the run's ServiceConfig as flags (the
    services' own argument definitions), each service's metrics port and sim worker index."""
    base = dataclasses.replace(cfg, run_dir=str(cfg.directory), token=None)
    plan = [(name, base) for name in ("monitor", "commander", "learner")]
    plan += [(f"sim-{w}", dataclasses.replace(base, worker=w)) for w in range(cfg.sim_workers)]
    out = []
    for name, c in plan:
        c = dataclasses.replace(c, metrics_port=metrics_port(cfg.metrics_port, name))
        out.append(Member(name, MODULES[name.split("-")[0]], service_argv(c)))
    return out


def metrics_port(configured: int | None, name: str) -> int | None:
    """A service's /metrics port when the launcher is given one port for the whole run: a
    positive port is the first of a block (monitor P, commander P+1, learner P+2, sim-i P+3+i);
    None (each service's default), 0 (free ports) and negative (off) pass through."""
    if configured is None or configured <= 0:
        return configured
    offset = {"monitor": 0, "commander": 1, "learner": 2}
    if name in offset:
        return configured + offset[name]
    return configured + 3 + int(name.removeprefix("sim-"))


class HeartbeatWatch:
    """Which services have sent a heartbeat (the launcher's readiness signal)."""

    def __init__(self, bus: Bus, run_id: str):
        self.seen: dict[str, float] = {}
        self._cond = threading.Condition()
        self._sub = bus.subscribe(topics.HEARTBEAT.subscription(run_id), self._on)

    def _on(self, key: str, msg: pb.Heartbeat) -> None:
        with self._cond:
            self.seen[msg.service] = time.monotonic()
            self._cond.notify_all()

    def wait(self, name: str, timeout_s: float, alive: Callable[[], bool] = lambda: True) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while name not in self.seen:
                left = deadline - time.monotonic()
                if left <= 0 or not alive():
                    return False
                self._cond.wait(min(left, 0.2))
        return True

    def close(self) -> None:
        self._sub.close()


def with_token(cfg: ServiceConfig) -> ServiceConfig:
    """``cfg`` with the run's control token set: the configured one (``--token`` /
    ``$DAGCRAFT_TOKEN``) or, when none is, a fresh random one for this run only (so a Control
    from outside the run is refused even when nobody set a token)."""
    return dataclasses.replace(cfg, token=control_token(cfg) or secrets.token_urlsafe(24))


def _with_router(stack: ExitStack, cfg: ServiceConfig, connect: str | None) -> ServiceConfig:
    if connect:
        return dataclasses.replace(cfg, connect=connect)
    router = stack.enter_context(Router())
    log.info("embedded Zenoh router on %s", router.endpoint)
    return dataclasses.replace(cfg, connect=router.endpoint)


# ---- processes ------------------------------------------------------------------------------------
def up(cfg: ServiceConfig, *, connect: str | None = None, ready_timeout_s: float = 60.0,
       restart: str = "no") -> int:  # fmt: skip
    """Run every service as an OS process until the learner finishes (exit 0), one dies
    unexpectedly (exit 1, after stopping the rest) or Ctrl-C (exit 130)."""
    with ExitStack() as stack:
        cfg = resolve_bus_mode(_with_router(stack, with_token(cfg), connect))
        log.info("services in %s mode on the router %s", cfg.bus_mode, cfg.connect)
        bus = stack.enter_context(open_bus(cfg, "launcher"))  # its Zenoh config file, if any
        watch = HeartbeatWatch(bus, cfg.run_id)
        stack.callback(watch.close)
        procs: dict[str, subprocess.Popen] = {}
        token = cfg.token or ""
        stopping = threading.Event()

        def on_signal(*_):
            stopping.set()

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        stack.callback(lambda: [signal.signal(s, h) for s, h in old.items()])
        plan = members(cfg)
        try:
            # the monitor first, so the recording holds every message; then the rest at once
            for batch in (plan[:1], plan[1:]):
                for m in batch:
                    procs[m.name] = _spawn(m, token)
                for m in batch:
                    if not watch.wait(
                        m.name, ready_timeout_s, alive=lambda m=m: procs[m.name].poll() is None
                    ):
                        log.error("%s did not come up (exit code %s)", m.name, procs[m.name].poll())
                        return 1
                    log.info("%s is up (pid %d)", m.name, procs[m.name].pid)
            lost_at: float | None = None  # when the launcher lost its router
            while not stopping.is_set():
                if bus.routers() == 0 and cfg.router_grace_s > 0:
                    lost_at = lost_at or time.monotonic()
                    if time.monotonic() - lost_at >= cfg.router_grace_s:
                        log.error("no Zenoh router at %s for %.0f s (--router-grace-s): "
                                  "stopping the run", cfg.connect, cfg.router_grace_s)  # fmt: skip
                        return ROUTER_GONE
                else:
                    lost_at = None
                learner = procs["learner"]
                if learner.poll() == 0:
                    log.info("training finished; stopping the other services")
                    return 0
                for m in plan:
                    rc = procs[m.name].poll()
                    if rc is None:
                        continue
                    if rc == 0 and m.name != "learner" and _wait_exit(learner, 5.0) == 0:
                        log.info("training finished; stopping the other services")
                        return 0  # it stopped on the learner's STOP
                    if rc == ROUTER_GONE:
                        log.error("%s gave up on the Zenoh router at %s; stopping the run",
                                  m.name, cfg.connect)  # fmt: skip
                        return ROUTER_GONE
                    if restart == "on-failure" and rc != 0:
                        log.warning("%s exited with %s; restarting it", m.name, rc)
                        procs[m.name] = _spawn(_restarted(m, cfg), token)
                        continue
                    log.error("%s exited unexpectedly (exit code %s); stopping the run", m.name, rc)
                    return 1
                time.sleep(0.2)
            log.info("interrupted; stopping the services")
            return 130
        finally:
            _stop_all(procs)
            _print_summary(cfg)


def _print_summary(cfg: ServiceConfig) -> None:
    """What the run did, where its recording is and how to look at it (after every service
    stopped, so the recording is closed)."""
    from dagcraft.summary import last_stats, summary_lines
    from dagcraft.world import load_world

    try:
        spec = load_world(cfg.train_config().world)
        lines = summary_lines(last_stats(cfg.directory), spec, cfg.directory, cfg.run_id,
                              cfg.dashboard_port if cfg.dashboard_port and cfg.dashboard_port > 0 else 9180)  # fmt: skip
    except Exception as exc:  # a summary is never worth a failed run
        log.debug("no summary: %s", exc)
        return
    print("\n".join(["", *lines]), flush=True)


def _restarted(m: Member, cfg: ServiceConfig) -> Member:
    """How a crashed service comes back: the learner resumes from its checkpoint when it has
    one (same policy version line; the sims fetch the current weights it republishes), the
    others start as they did (a monitor opens the next MCAP segment by itself)."""
    ckpt = cfg.directory / CHECKPOINT
    if m.name == "learner" and "--resume" not in m.args:
        if ckpt.exists():
            return dataclasses.replace(m, args=[*m.args, "--resume"])
        log.warning("learner: no checkpoint yet in %s: it starts over (the updates so far are "
                    "lost; checkpoint_every / checkpoint_every_s bound this)", cfg.directory)  # fmt: skip
    return m


def _wait_exit(proc: subprocess.Popen, timeout_s: float) -> int | None:
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return None


#: ``$MALLOC_ARENA_MAX`` of the services ``dagcraft up`` starts, where the environment has none.
MALLOC_ARENA_MAX = "2"


def _spawn(m: Member, token: str) -> subprocess.Popen:
    # the token travels by environment, never on the command line (visible in ps)
    env = dict(os.environ, PYTHONUNBUFFERED="1", **{TOKEN_ENV: token})
    # at most 2 glibc malloc arenas per service unless the environment says otherwise (glibc
    # gives threads arenas of their own); measured: a lower RSS level, the same growth
    # (docs/reliability.md, Soak)
    env.setdefault("MALLOC_ARENA_MAX", MALLOC_ARENA_MAX)
    proc = subprocess.Popen(
        [sys.executable, "-m", m.module, *m.args],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True,
    )  # fmt: skip
    threading.Thread(target=_pump, args=(m.name, proc), daemon=True).start()
    return proc


def _pump(name: str, proc: subprocess.Popen) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        sys.stdout.write(f"[{name:>9}] {line}")
        sys.stdout.flush()


def terminate(proc: subprocess.Popen, grace_s: float) -> None:
    """SIGTERM ``proc`` if it still runs (a launcher stops its services first), then SIGKILL it
    if it has not exited within ``grace_s``."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _stop_all(procs: dict[str, subprocess.Popen], grace_s: float = 10.0) -> None:
    """SIGTERM every service, the monitor last (so it records everyone's goodbyes), then SIGKILL
    whatever has not stopped within ``grace_s``."""
    others = [n for n in procs if n != "monitor"]
    for group in (others, ["monitor"] if "monitor" in procs else []):
        for name in group:
            if procs[name].poll() is None:
                procs[name].send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for name in group:
            p = procs[name]
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0fs; killing it", name, grace_s)
                p.kill()
                p.wait()


# ---- threads of one process (tests) -------------------------------------------------------------------
@dataclass
class InProcessRun:
    cfg: ServiceConfig
    stops: dict[str, threading.Event]
    threads: dict[str, threading.Thread]
    errors: dict[str, BaseException]


def run_in_process(cfg: ServiceConfig, *, timeout_s: float = 120.0, commander_backend=None,
                   ready_timeout_s: float = 30.0) -> InProcessRun:  # fmt: skip
    """All services as threads over real Zenoh sessions on loopback, until the learner finishes
    (or ``timeout_s``); then the others are stopped. ``commander_backend`` swaps the
    commander's backend (a fake, in tests)."""
    from dagcraft.services.commander import service as commander_svc
    from dagcraft.services.learner import service as learner_svc
    from dagcraft.services.monitor import service as monitor_svc
    from dagcraft.services.sim import service as sim_svc

    with ExitStack() as stack:
        cfg = _with_router(stack, with_token(cfg), None)
        # threads of one process, often several runs on one machine (tests): free metrics ports
        # unless told otherwise, and no dashboard unless asked for (metrics.endpoints() lists them)
        cfg = dataclasses.replace(
            cfg,
            metrics_port=0 if cfg.metrics_port is None else cfg.metrics_port,
            dashboard_port=-1 if cfg.dashboard_port is None else cfg.dashboard_port,
        )
        bus = stack.enter_context(Bus.connect(cfg.connect, mode="client", name="launcher"))
        watch = HeartbeatWatch(bus, cfg.run_id)
        stack.callback(watch.close)
        run = InProcessRun(cfg, {}, {}, {})

        def target(name: str, fn, c: ServiceConfig):
            def go():
                try:
                    fn(c, run.stops[name])
                except BaseException as exc:  # reported to the caller, never silent
                    run.errors[name] = exc
                    log.exception("%s failed", name)

            return go

        def commander_main(c, stop):
            from dagcraft.service import run_service

            def factory(c, ctx):
                return commander_svc.CommanderService(c, ctx, backend=commander_backend)

            run_service("commander", c, factory, stop)

        plan = [
            ("monitor", monitor_svc.main, cfg),
            ("commander", commander_main, cfg),
            ("learner", learner_svc.main, cfg),
        ]
        plan += [
            (f"sim-{w}", sim_svc.main, dataclasses.replace(cfg, worker=w))
            for w in range(cfg.sim_workers)
        ]
        plan = [
            (name, fn, dataclasses.replace(c, metrics_port=metrics_port(c.metrics_port, name)))
            for name, fn, c in plan
        ]
        try:
            for name, fn, c in plan:
                run.stops[name] = threading.Event()
                th = threading.Thread(target=target(name, fn, c), name=name, daemon=True)
                run.threads[name] = th
                th.start()
                if not watch.wait(name, ready_timeout_s, alive=th.is_alive):
                    raise RuntimeError(f"{name} did not come up: {run.errors.get(name)!r}")
            run.threads["learner"].join(timeout_s)
            if run.threads["learner"].is_alive():
                raise TimeoutError(f"the learner did not finish within {timeout_s}s")
        finally:
            for name in [n for n, _, _ in plan if n.startswith("sim")] + [
                "learner",
                "commander",
                "monitor",
            ]:
                if name in run.stops:
                    run.stops[name].set()
                    run.threads[name].join(10.0)
        return run
