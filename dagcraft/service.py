"""What every service process shares: its typed config, the bus connection, a heartbeat, the
control channel, and a clean stop on SIGINT/SIGTERM or a STOP control message.

A service module (``services/<name>/service.py``) is a thin shell: ``main(config)`` builds the
component's core, wires it to the bus through a ``ServiceContext`` and loops until stopped.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import hmac
import inspect
import itertools
import json
import logging
import os
import signal
import textwrap
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from dagcraft import health, metrics, topics
from dagcraft.bus import Bus, is_loopback, warn_once
from dagcraft.codec import header
from dagcraft.config import TrainConfig, load_config
from dagcraft.proto import pb
from dagcraft.text import clean_text
from dagcraft.world import load_world

log = logging.getLogger("dagcraft.service")

#: Exit code of a service that gave up on its Zenoh router (``router_grace_s`` without one):
#: not a crash, so ``dagcraft up --restart on-failure`` does not restart it.
ROUTER_GONE = 3


@dataclass
class ServiceConfig:
    """Settings every service takes (the training config file says the rest)."""

    config: str = "configs/hrl_oracle.yaml"
    """Training config YAML shared by all services of a run."""
    connect: str = "tcp/127.0.0.1:7447"
    """Zenoh router endpoint to connect to (client mode)."""
    bus_mode: str = "client"
    """How a service joins the bus: 'client' (every message goes through the router) or 'peer'
    (each service also listens on a free 127.0.0.1 port and, introduced by the router, sends
    to the others directly: one hop instead of two; one host only). A Zenoh config file, when
    given, decides instead. ``dagcraft up`` takes 'auto' too, its default: peer when the router
    is on this host, client otherwise (a service started alone, e.g. in compose: client)."""
    run_id: str = "run"
    """Run id: the second chunk of every key; recordings go to runs/<run_id>/."""
    worker: int = 0
    """Sim worker index (sim service only)."""
    sim_workers: int = 1
    """How many sim workers share the envs (the learner waits for all shards)."""
    run_dir: str | None = None
    """Run directory (checkpoints, recordings); default runs/<run_id>."""
    resume: bool = False
    """Learner: continue from the run directory's checkpoint."""
    heartbeat_s: float = 1.0
    """Seconds between heartbeats."""
    malloc_trim_s: float = 60.0
    """Every this many seconds hand the C heap's free pages back to the OS (glibc's
    ``malloc_trim(0)``, every arena): the bus's threads allocate in malloc arenas of their
    own, where freed memory otherwise stays resident. Measured with the arena cap of
    ``dagcraft up``: a lower RSS level, not a flat one (docs/reliability.md, Soak). 0: never."""
    router_grace_s: float = 60.0
    """Give up (exit 3, saying why) after this many seconds without a Zenoh router; a router
    that comes back sooner is rejoined by itself. 0: wait for ever."""
    health_dir: str | None = None
    """Also write each heartbeat to <dir>/<service>.json, for ``dagcraft health`` (a container's
    healthcheck); default ``$DAGCRAFT_HEALTH_DIR``, no file when neither is set."""
    max_policy_lag: int = 1
    """Sim: how many policy versions a rollout may lag behind (0: strictly on-policy)."""
    commander_timeout_s: float = 30.0
    """Sim: an env waits at most this long for an assignment, then keeps its options (fallback)."""
    token: str | None = None
    """Shared control token (Control.token); default ``$DAGCRAFT_TOKEN``. Prefer the
    environment: a command-line flag is visible to every user in ``ps``."""
    total_steps: int | None = None
    """Override the config's env-step budget."""
    learner_threads: int | None = None
    """Learner torch threads; default: the cores left after one per sim worker (at least 1)."""
    metrics_host: str = "127.0.0.1"
    """Address the /metrics server (and the monitor's dashboard) binds; 0.0.0.0 in containers."""
    metrics_port: int | None = None
    """Prometheus /metrics port: None = the service's default (monitor 9100, commander 9101,
    learner 9102, sim 9103 + worker), 0 = a free port, negative = no metrics server. Given to
    ``dagcraft up``, a positive port is the first of a block: monitor P, commander P+1,
    learner P+2, sim-i P+3+i."""
    dashboard_port: int | None = None
    """Monitor: the dashboard's port: None = 9180, 0 = a free port, negative = no dashboard."""
    segment_mb: float = 512.0
    """Monitor: start the next recording segment once the current one holds this many MiB
    (0: one segment for the whole run). An MCAP writer keeps its file's chunk index in memory
    until the file closes (~1.4 KB a chunk, about one chunk per update), so an unbounded
    segment grows the monitor by ~12 MiB an hour (docs/reliability.md)."""
    tensorboard: str | None = None
    """Learner: also write the training statistics as TensorBoard event files to this folder."""
    deterministic: bool = False
    """A run that is a function of its config and seed only: sims strictly on-policy (lag 0)
    and each report answered before the next env step, one torch thread per process. Slower;
    the stats equal an in-process ``dagcraft train --deterministic`` run's, update for update."""
    zenoh_config: str | None = None
    """Zenoh config file (JSON5) to open the bus from instead of connecting to ``connect``
    (multi-host: TLS + user/password, ``deploy/zenoh/secure/client-<user>.json5``); default
    ``$DAGCRAFT_ZENOH_CONFIG``. ``{service}`` in the path becomes the service kind (``sim``,
    ``learner``, ``commander``, ``monitor``, ``launcher``). The file names the router; it must
    turn multicast scouting off (checked)."""

    def train_config(self) -> TrainConfig:
        cfg = load_config(self.config)
        if self.total_steps is not None:
            cfg.total_steps = self.total_steps
        return cfg

    @property
    def directory(self) -> Path:
        return Path(self.run_dir or Path("runs") / self.run_id)


_ARG_TYPES = {"str": str, "int": int, "float": float, "int | None": int, "str | None": str}
BUS_MODES = ("client", "peer")
#: ``dagcraft up``'s: ``auto`` is peer when the router is on this host, else client
LAUNCHER_BUS_MODES = ("auto", *BUS_MODES)
_ARG_CHOICES = {"bus_mode": BUS_MODES}  # fields whose flag takes one of a few values


def field_docs(cls) -> dict[str, str]:
    """Each dataclass field's docstring (the string literal under it), by field name."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    out = {}
    for node, nxt in itertools.pairwise(body):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)):  # fmt: skip
            out[node.target.id] = " ".join(str(nxt.value.value).split())
    return out


def add_arguments(p: argparse.ArgumentParser, *, exclude: tuple[str, ...] = (),
                  defaults: dict | None = None, choices: dict | None = None) -> None:  # fmt: skip
    """One ``--flag`` per ServiceConfig field (its docstring as the help), but ``exclude``;
    ``defaults`` and ``choices`` override a field's default and allowed values (what ``dagcraft
    up`` takes differently)."""
    docs = field_docs(ServiceConfig)
    for f in dataclasses.fields(ServiceConfig):
        if f.name in exclude:
            continue
        flag = "--" + f.name.replace("_", "-")
        default = (defaults or {}).get(f.name, f.default)
        helptext = docs.get(f.name, "").replace("%", "%%")
        if str(f.type) == "bool":
            p.add_argument(flag, action="store_true", help=helptext)
        else:
            allowed = (choices or {}).get(f.name, _ARG_CHOICES.get(f.name))
            p.add_argument(flag, type=_ARG_TYPES[str(f.type)], default=default, help=helptext,
                           choices=allowed)  # fmt: skip


def config_from_args(args: argparse.Namespace, **overrides) -> ServiceConfig:
    """The ServiceConfig of parsed arguments (fields not on the command line keep their
    defaults; ``overrides`` win)."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(ServiceConfig)
              if hasattr(args, f.name)}  # fmt: skip
    # argv holds a byte that is not UTF-8 as a lone surrogate (surrogateescape): cleaned here,
    # it cannot reach a key expression or a message's header
    values = {k: clean_text(v) if isinstance(v, str) else v for k, v in values.items()}
    return ServiceConfig(**{**values, **overrides})


def service_argv(cfg: ServiceConfig, *, exclude: tuple[str, ...] = ("token",)) -> list[str]:
    """The command line of a service process for ``cfg``: every field that differs from its
    default (the token never: it travels by environment)."""
    argv: list[str] = []
    for f in dataclasses.fields(ServiceConfig):
        value = getattr(cfg, f.name)
        if f.name in exclude or value == f.default:
            continue
        flag = "--" + f.name.replace("_", "-")
        argv += [flag] if isinstance(value, bool) else [flag, str(value)]
    return argv


def parse_service_args(description: str, argv: list[str] | None = None) -> ServiceConfig:
    p = argparse.ArgumentParser(description=description)
    add_arguments(p)
    return config_from_args(p.parse_args(argv))


class ServiceContext:
    """Bus + heartbeat + control for one service. ``stop`` is set on STOP, SIGINT or SIGTERM."""

    def __init__(self, name: str, cfg: ServiceConfig, *, stop: threading.Event | None = None,
                 bus: Bus | None = None, obeys_broadcast_stop: bool = True):  # fmt: skip
        self.name, self.cfg = name, cfg
        # the monitor ignores a run-wide STOP: it is stopped last, to record everyone's goodbyes
        self.obeys_broadcast_stop = obeys_broadcast_stop
        self.stop = stop or threading.Event()
        self.started = time.monotonic()
        self.bus = bus or open_bus(cfg, name)
        self._own_bus = bus is None
        self.state = pb.Heartbeat.STATE_STARTING
        self.counters: dict[str, int] = {}
        self.policy_version = 0
        self.queue_depth = 0
        self.detail = ""
        self.metrics = metrics.ServiceMetrics(
            name, run_id=cfg.run_id, counters=lambda: self.counters, bus_stats=self.bus.stats,
            option_names=lambda: [o.name for o in load_world(cfg.train_config().world).options],
        )  # fmt: skip
        self._serve_metrics()
        self._hb = threading.Thread(
            target=self._heartbeat_loop, name=f"{name}-heartbeat", daemon=True
        )
        self.control_handlers: list = []  # callables(msg) for commands other than STOP
        # router outages: watched when the bus came up through a router (not a router-less mesh)
        self.exit_code = 0
        self.outage_handlers: list = []  # callables(start_ns, end_ns) once a router is back
        self._watch_router = self.bus.routers() > 0
        self._outage: tuple[int, float] | None = None  # (wall ns, monotonic) it began
        self._control = self.bus.subscribe(topics.CONTROL.key(cfg.run_id), self._on_control)
        self._memprofile = MemoryProfile.from_env(name)

    def _serve_metrics(self) -> None:
        """Start /metrics; a port that cannot be bound costs the metrics, not the service."""
        port = metrics.resolve_port(self.name, self.cfg.metrics_port)
        if port is None:
            return
        try:
            self.metrics.serve(self.cfg.metrics_host, port)
        except OSError as exc:
            log.error("%s: no metrics server on %s:%d: %s", self.name, self.cfg.metrics_host,
                      port, exc)  # fmt: skip

    def ready(self) -> None:
        """Start heartbeating: the first heartbeat tells the launcher this service's
        subscriptions are declared."""
        if not self._hb.is_alive():
            self._hb.start()

    def key(self, topic: topics.Topic, **parts) -> str:
        return topic.key(self.cfg.run_id, **parts)

    def publish(self, topic: topics.Topic, msg, **parts) -> None:
        msg.header.CopyFrom(header(self.cfg.run_id, self.name))
        nbytes = self.bus.publish(self.key(topic, **parts), msg)
        self.count(f"published_{topic.name}")
        self.metrics.observe(topic, msg, nbytes)

    def count(self, what: str, n: int = 1) -> None:
        self.counters[what] = self.counters.get(what, 0) + n

    def _on_control(self, key: str, msg: pb.Control) -> None:
        # Authenticate first: a Control without the run's token is refused and counted, never
        # obeyed (whatever it targets). Constant-time compare; the token is never logged.
        if not hmac.compare_digest(msg.token.encode(), control_token(self.cfg).encode()):
            self.count("control_refused")
            warn_once(log, (self.name, key, "control_refused"),
                      "%s: refused a Control (command %s from %r) without the run's token",
                      self.name, pb.Control.Command.Name(msg.command) if msg.command in
                      pb.Control.Command.values() else msg.command, msg.header.sender)  # fmt: skip
            return
        if msg.target and msg.target != self.name and not self.name.startswith(msg.target):
            return
        if (
            not msg.target
            and not self.obeys_broadcast_stop
            and msg.command == pb.Control.COMMAND_STOP
        ):
            return
        if msg.command == pb.Control.COMMAND_STOP:
            log.info("%s: STOP received (%s)", self.name, msg.reason or "no reason given")
            self.stop.set()
            return
        for handler in self.control_handlers:
            handler(msg)

    def check_router(self) -> None:
        """Each heartbeat: notice a router outage, its end (handlers get its span), and give up
        once it lasts ``router_grace_s`` (exit code 3). The bus's link events give each outage
        the time Zenoh saw the link close and reopen, so a router that restarts between two
        heartbeats is an outage too (a short one); polling the router count is the backstop."""
        if not self._watch_router or self.bus.closed:
            return
        for up, ns in self.bus.router_events():
            if not up and self._outage is None:
                self._begin_outage(ns)
            elif up and self._outage is not None:
                self._end_outage(ns)
        up = self.bus.routers() > 0
        if not up and self._outage is None:
            self._begin_outage(time.time_ns())
        elif up and self._outage is not None:
            self._end_outage(time.time_ns())
        elif not up and 0 < self.cfg.router_grace_s <= time.monotonic() - self._outage[1]:
            log.error("%s: no Zenoh router at %s for %.0f s (--router-grace-s %g): giving up",
                      self.name, self.cfg.connect, time.monotonic() - self._outage[1],
                      self.cfg.router_grace_s)  # fmt: skip
            self.exit_code = ROUTER_GONE
            self._watch_router = False
            self.stop.set()

    def _begin_outage(self, start_ns: int) -> None:
        ago_s = max(0.0, (time.time_ns() - start_ns) / 1e9)
        self._outage = (start_ns, time.monotonic() - ago_s)
        self.count("router_outages")
        log.warning("%s: lost the Zenoh router (%s); what is published meanwhile is lost; "
                    "reconnecting%s", self.name, self.cfg.connect,
                    f", giving up after {self.cfg.router_grace_s:g} s"
                    if self.cfg.router_grace_s > 0 else "")  # fmt: skip

    def _end_outage(self, end_ns: int) -> None:
        (start_ns, _), self._outage = self._outage, None
        log.warning("%s: the Zenoh router is back after %.1f s", self.name,
                    max(0, end_ns - start_ns) / 1e9)  # fmt: skip
        for handler in self.outage_handlers:
            handler(start_ns, end_ns)

    @property
    def outage(self) -> int | None:
        """Wall time (ns) the current router outage began; None while connected."""
        return self._outage[0] if self._outage is not None else None

    def _heartbeat_loop(self) -> None:
        next_trim = time.monotonic() + self.cfg.malloc_trim_s
        while True:
            self.check_router()
            self.heartbeat()
            if self._memprofile is not None:
                self._memprofile.maybe_sample(self.queue_depth)
            if self.cfg.malloc_trim_s > 0 and time.monotonic() >= next_trim:
                next_trim = time.monotonic() + self.cfg.malloc_trim_s
                if malloc_trim():
                    self.count("malloc_trims")
            if self.stop.wait(self.cfg.heartbeat_s):
                return

    def heartbeat(self) -> None:
        msg = pb.Heartbeat(
            service=self.name, pid=os.getpid(), uptime_s=time.monotonic() - self.started,
            state=self.state, queue_depth=self.queue_depth, policy_version=self.policy_version,
            counters=self._all_counters(), detail=clean_text(self.detail),
        )  # fmt: skip
        try:
            self.publish(topics.HEARTBEAT, msg, service=self.name)
        except Exception as exc:  # the bus is closing: a heartbeat is never worth a crash
            log.debug("%s: heartbeat not sent: %s", self.name, exc)
            return
        directory = self.cfg.health_dir or os.environ.get(health.ENV)
        if directory:
            try:
                state = pb.Heartbeat.State.Name(msg.state).removeprefix("STATE_").lower()
                health.write(directory, self.name, state=state, pid=msg.pid,
                             policy_version=msg.policy_version)  # fmt: skip
            except OSError as exc:
                warn_once(log, (self.name, "health_file"), "%s: no health file in %s: %s",
                          self.name, directory, exc)  # fmt: skip

    def _all_counters(self) -> dict[str, int]:
        """The service's own counters plus the bus's rejections by reason."""
        out = dict(self.counters)
        for reason, n in self.bus.rejected.items():
            out[f"bus_rejected_{reason}"] = n
        out["bus_callback_errors"] = self.bus.callback_errors
        return out

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM stop the service cleanly (main thread of a process only)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop.set())

    def close(self) -> None:
        # Stop receiving first: callbacks that publish (the commander answers inline) would
        # otherwise keep publishing after the final heartbeat and its counters would lag.
        if self._own_bus:
            self.bus.close_subscriptions()
        else:
            self._control.close()
        self.state = pb.Heartbeat.STATE_STOPPING
        self.heartbeat()
        self.stop.set()
        if self._hb.is_alive():
            self._hb.join(timeout=2.0)
        self._control.close()
        self.metrics.close()
        if self._own_bus:
            self.bus.close()

    def __enter__(self) -> ServiceContext:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Service:
    """What a service shell is: built by ``factory(cfg, ctx)``, then :meth:`run` until the
    context's stop, then :meth:`close`."""

    def run(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Release what the service holds (default: nothing)."""


def run_service(name: str, cfg: ServiceConfig, factory, stop: threading.Event | None = None,
                **ctx_kwargs) -> int:  # fmt: skip
    """The body of every service's ``main``: open the context, build the service with
    ``factory(cfg, ctx)``, announce readiness (first heartbeat), run, close. A process (no
    ``stop`` given) also stops on SIGINT/SIGTERM."""
    with ServiceContext(name, cfg, stop=stop, **ctx_kwargs) as ctx:
        if stop is None:
            ctx.install_signal_handlers()
        svc = factory(cfg, ctx)
        ctx.ready()
        try:
            svc.run()
        finally:
            svc.close()
    return ctx.exit_code


def service_entry(name: str, main, doc: str | None) -> None:
    """``python -m dagcraft.services.<name>.service``: logging, arguments, exit code."""
    setup_logging(name)
    raise SystemExit(main(parse_service_args(doc)))


ZENOH_CONFIG_ENV = "DAGCRAFT_ZENOH_CONFIG"


def zenoh_config_path(cfg: ServiceConfig, name: str) -> str | None:
    """The Zenoh config file of service ``name`` (``sim-0`` -> kind ``sim``): ``cfg.zenoh_config``
    or ``$DAGCRAFT_ZENOH_CONFIG``, with ``{service}`` replaced by the kind; None: connect to
    ``cfg.connect`` with the generated loopback client config."""
    template = cfg.zenoh_config or os.environ.get(ZENOH_CONFIG_ENV) or None
    if template is None:
        return None
    kind = name.split("-", 1)[0]
    return template.replace("{service}", kind)


def resolve_bus_mode(cfg: ServiceConfig) -> ServiceConfig:
    """``bus_mode: auto`` (the launcher's default) made concrete: ``peer`` when the router
    ``cfg.connect`` names is on this host (a loopback endpoint) and no Zenoh config file is
    configured, else ``client``. Peer mode sends between services directly (one host: each
    listens on a loopback port); a router elsewhere, or a config file's own endpoints, keep
    every message going through the router."""
    if cfg.bus_mode != "auto":
        return cfg
    local = is_loopback(cfg.connect) and zenoh_config_path(cfg, "launcher") is None
    return dataclasses.replace(cfg, bus_mode="peer" if local else "client")


def open_bus(cfg: ServiceConfig, name: str) -> Bus:
    """The bus of service ``name``: from its Zenoh config file when one is configured (see
    :func:`zenoh_config_path`), else a client of ``cfg.connect``."""
    path = zenoh_config_path(cfg, name)
    if path is not None:
        log.info("%s: opening the bus from Zenoh config %s", name, path)
        return Bus.connect(cfg.connect, name=name, config_file=path)
    if cfg.bus_mode not in BUS_MODES:
        raise ValueError(f"bus_mode must be 'client' or 'peer', not {cfg.bus_mode!r}")
    bus = Bus.connect(cfg.connect, mode=cfg.bus_mode, name=name)
    log.info("%s: on the bus in %s mode (router %s)", name, cfg.bus_mode, cfg.connect)
    return bus


MEMPROFILE_ENV = "DAGCRAFT_MEMPROFILE"


def rss_kib(pid: int | str = "self") -> int | None:
    """Resident memory (VmRSS) of a process in KiB, from /proc (None where unreadable)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def malloc_trim() -> bool:
    """glibc's ``malloc_trim(0)``: return the free pages of every malloc arena to the OS.
    True if memory was released; False if none was, or where the C library has no such call."""
    import ctypes

    try:
        fn = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):
        return False
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return bool(fn(0))


def mallinfo() -> dict[str, int]:
    """glibc's ``mallinfo2()`` in KiB: ``in_use`` (allocated by malloc, native code included),
    ``free`` (held by malloc's arenas but free: fragmentation or not yet trimmed), ``mmapped``."""
    import ctypes

    class _Info(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks",
                    "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]  # fmt: skip

    try:
        fn = ctypes.CDLL(None).mallinfo2
    except (OSError, AttributeError):
        return {}
    fn.restype = _Info
    i = fn()
    return {"in_use": i.uordblks // 1024, "free": i.fordblks // 1024, "mmapped": i.hblkhd // 1024}


def smaps_rss() -> dict[str, int]:
    """Resident KiB of this process by mapping kind: heap, anon (malloc arenas, mmaps), shm, files."""
    out: dict[str, int] = {}
    kind = "anon"
    try:
        for line in Path("/proc/self/smaps").read_text().splitlines():
            head = line.split()
            if head and "-" in head[0] and len(head) >= 5:
                path = head[5] if len(head) > 5 else ""
                kind = ("heap" if path == "[heap]" else "anon" if not path or path.startswith("[anon")
                        else "shm" if path.startswith("/dev/shm") or "SYSV" in path
                        else "stack" if path.startswith("[stack") else "file")  # fmt: skip
            elif head and head[0] == "Rss:":
                out[kind] = out.get(kind, 0) + int(head[1])
    except (OSError, ValueError, IndexError):
        pass
    return out


class MemoryProfile:
    """Diagnostic (opt-in: ``$DAGCRAFT_MEMPROFILE=DIR`` or ``DIR,learner,sim`` for only the
    services whose names start with those): every ``every_s`` seconds the heartbeat thread
    appends one JSON line to ``DIR/<service>.memory.jsonl``: RSS, the Python heap traced by
    ``tracemalloc`` (current, peak) and its 15 largest allocation sites, glibc's malloc
    counters, RSS by mapping kind, and the service's queue depth. Python-heap flat while RSS grows = native memory (torch, malloc
    arenas, Zenoh), not a Python object kept alive. tracemalloc slows allocation: diagnosis only.
    """

    def __init__(self, name: str, folder: Path, every_s: float = 10.0):
        import tracemalloc

        self.tracemalloc = tracemalloc
        self.path = folder / f"{name}.memory.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.every_s, self.next = every_s, time.monotonic() + every_s
        tracemalloc.start(1)

    @classmethod
    def from_env(cls, name: str) -> MemoryProfile | None:
        folder, *only = os.environ.get(MEMPROFILE_ENV, "").split(",")
        if not folder or (only and not any(name.startswith(o) for o in only)):
            return None
        return cls(name, Path(folder))

    def maybe_sample(self, queue_depth: int = 0) -> None:
        now = time.monotonic()
        if now < self.next:
            return
        self.next = now + self.every_s
        try:
            tm = self.tracemalloc
            cur, peak = tm.get_traced_memory()
            top = tm.take_snapshot().statistics("lineno")[:15]
            line = {"t": time.time(), "rss_kib": rss_kib(), "traced_kib": cur // 1024,
                    "traced_peak_kib": peak // 1024, "queue_depth": queue_depth,
                    "malloc": mallinfo(), "maps": smaps_rss(),
                    "top": [[str(s.traceback[0]), s.size // 1024, s.count] for s in top]}  # fmt: skip
            with self.path.open("a") as f:
                f.write(json.dumps(line) + "\n")
        except Exception as exc:  # a diagnostic never costs the service
            log.debug("memory profile sample failed: %s", exc)


TOKEN_ENV = "DAGCRAFT_TOKEN"


def control_token(cfg: ServiceConfig | None = None) -> str:
    """The run's shared control token: ``cfg.token``, else ``$DAGCRAFT_TOKEN``, else ``""``.

    ``""`` (nothing configured) means control is unauthenticated: only a Control with an empty
    token is obeyed. ``dagcraft up`` and ``run_in_process`` always configure one (a random
    token per run, see docs/decisions.md), so that only happens to hand-started services.
    """
    if cfg is not None and cfg.token:
        return clean_text(cfg.token)
    return clean_text(os.environ.get(TOKEN_ENV, ""))  # valid UTF-8: it is compared as bytes


def send_control(
    bus: Bus, run_id: str, command: int, *, reason: str = "", target: str = "",
    token: str | None = None, aliases: dict[str, str] | None = None,
) -> None:  # fmt: skip
    """Publish a Control carrying the run's token (``token``, default :func:`control_token`).
    Its text (an operator's reason, target, aliases) is made valid UTF-8 first."""
    msg = pb.Control(
        header=header(run_id, "launcher"), command=command, reason=clean_text(reason),
        target=clean_text(target), token=clean_text(control_token() if token is None else token),
        aliases={clean_text(k): clean_text(v) for k, v in (aliases or {}).items()},
    )  # fmt: skip
    bus.publish(topics.CONTROL.key(run_id), msg)


def setup_logging(name: str) -> None:
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s %(levelname)s {name}: %(message)s")
