"""The one place dagcraft touches Zenoh: configs, a router, and a protobuf message bus.

Every service (sim, learner, commander, monitor, recorder) talks to the others through a
:class:`Bus`, a thin wrapper around one ``zenoh.Session`` (eclipse-zenoh 1.10):

* **Configs** (:func:`zenoh_config`, :func:`config_json`) are always built here, never taken from
  Zenoh's defaults: multicast scouting is off, gossip scouting is off (or, for peer meshes,
  on with ``multihop=false`` and only loopback listeners), and every endpoint is an explicit
  ``tcp/HOST:PORT`` (the host defaults to ``127.0.0.1``). :func:`config_json` gives the same
  config as JSON text, to hand to ``zenohd -c`` or a container.
* **Router** (:class:`Router`): a Python session in ``router`` mode, listening on one TCP
  endpoint; no ``zenohd`` binary is needed for tests or a single-host run. Buses connect to it
  as ``client`` (the default: everything goes through the router) or as ``peer`` (peers learn
  each other's loopback listeners by gossip through the router and then talk directly; without
  gossip a Zenoh 1.10 router does not forward between two peers).
* **Publishing** (:meth:`Bus.publish`): the payload is the serialized protobuf, the Zenoh encoding
  is ``application/protobuf;<full message name>`` (``Encoding.APPLICATION_PROTOBUF.with_schema``)
  and the QoS comes from the key's :class:`~dagcraft.topics.Topic`: reliable topics use
  ``Reliability.RELIABLE`` + ``CongestionControl.BLOCK`` (nothing is dropped, publishers slow
  down instead), the others ``BEST_EFFORT`` + ``DROP``; ``express`` topics are not batched.
  One declared publisher is cached per key.
* **Subscribing** (:meth:`Bus.subscribe`): the callback receives ``(key, message)``, decoded with
  the class the encoding's schema names (or the topic's type when the schema is missing). A
  sample that cannot be trusted is *rejected*: it never reaches the callback, it is counted in
  :attr:`Bus.rejected` by reason and logged once per (key, reason). Reasons:

  ``oversized``     payload longer than ``max_payload_bytes`` (default 64 MiB, or
                    ``$DAGCRAFT_MAX_PAYLOAD_BYTES``)
  ``encoding``      an encoding other than ``application/protobuf`` (or the bare default)
  ``unknown_type``  a schema name that is no ``dagcraft.v1`` message (version skew?), or no
                    schema on a key of no topic
  ``wrong_type``    the schema names a known type other than the one the key's topic carries
  ``decode_error``  the bytes do not parse as that type (garbage, truncated)
  ``delete``        a Zenoh DELETE sample (dagcraft never deletes)
  ``internal``      an unexpected error while handling the sample (a bug; logged with traceback)

  Exceptions raised by the callback are caught, counted (:attr:`Bus.callback_errors`) and logged
  once per key; nothing ever raises into Zenoh's thread and the subscriber keeps running.
  Note that protobuf is not self-describing: a wrong-type payload *without* a schema can parse
  as the topic's type, so publishers must always set the schema (``publish`` does).
* **Recording / replay**: :meth:`Bus.subscribe_raw` hands ``(key, payload, schema, timestamp_ns)``
  to a recorder without decoding; :meth:`Bus.publish_raw` re-publishes recorded bytes.
* **Closing** (:meth:`Bus.close`): a bus that published first waits (at most
  :data:`FLUSH_TIMEOUT_S`) for the router to take in what it sent (:meth:`Bus.flush`, a query
  that travels behind the puts), since Zenoh drops what is still queued when a session closes.
* **Metrics**: :meth:`Bus.stats` returns per-key published / received message and byte counts.

A :class:`Bus` is thread-safe: publish from any thread. zenoh-python runs the callbacks of each
subscription on a Python thread of its own (in order per subscription, concurrently across
subscriptions, under the GIL); keep them short or hand messages to a queue (a slow callback
may back-pressure the publishers of a reliable topic). Nothing here prints; problems go to
``logging``.

Usage::

    from dagcraft import topics
    from dagcraft.bus import Bus, Router
    from dagcraft.proto import pb

    with Router() as router, Bus.connect(router.endpoint) as bus:
        bus.subscribe(topics.ROLLOUT.subscription("run1"), lambda key, msg: queue.put(msg))
        bus.publish(topics.ROLLOUT.key("run1", worker=0), pb.RolloutBatch(worker=0))
"""

from __future__ import annotations

import collections
import copy
import ipaddress
import json
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal, Self

import zenoh
from google.protobuf.message import Message

from dagcraft.proto import MESSAGE_TYPES
from dagcraft.topics import FLUSH, Topic, topic_of

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_MAX_PAYLOAD_BYTES",
    "MAX_PAYLOAD_ENV",
    "REJECT_REASONS",
    "Bus",
    "BusClosedError",
    "Router",
    "Subscription",
    "check_endpoint",
    "config_dict",
    "config_json",
    "encoding_for",
    "endpoint",
    "free_port",
    "load_config_file",
    "max_payload_from_env",
    "qos_for",
    "wait_for",
    "warn_once",
    "zenoh_config",
]

logger = logging.getLogger(__name__)

# Zenoh's own (Rust) log stays off unless $RUST_LOG asks for it (``RUST_LOG=zenoh=warn``: a
# closed link, a defragmentation error ...); it then goes to the process's stdout, which
# ``dagcraft up`` puts in the run's log.
zenoh.try_init_log_from_env()

#: Host of every endpoint unless a caller names another one.
DEFAULT_HOST = "127.0.0.1"
#: Largest payload a subscriber accepts (and a publisher sends) unless configured otherwise.
DEFAULT_MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
#: Environment variable overriding :data:`DEFAULT_MAX_PAYLOAD_BYTES` for every bus of a process
#: (the launcher's children inherit it), so a deployment can lower the limit without a flag.
MAX_PAYLOAD_ENV = "DAGCRAFT_MAX_PAYLOAD_BYTES"

#: How long a session waits for room in a full send queue of a reliable (BLOCK) topic before it
#: gives the link up (Zenoh's ``transport/link/tx/queue/congestion_control/block/wait_before_close``;
#: Zenoh's default is 5 s). Measured: a subscriber whose callback stalled 8 s lost 1,223 of
#: 2,800 reliable messages to the router closing its link after 5 s ("Unable to push non
#: droppable network message ... Closing transport!"); the bus promises that publishers slow
#: down instead. So dagcraft waits 30 s: a stall shorter than that pauses the publishers of
#: that link and loses nothing. A frozen process (SIGSTOP) still drops out after Zenoh's
#: lease (10 s). Set ``extra`` (or a config file) to change it.
BLOCK_WAIT_S = 30.0

#: How long Bus.close waits for the router to take in what the bus published (Bus.flush).
FLUSH_TIMEOUT_S = 2.0

#: Why a received sample may be rejected (the keys of :attr:`Bus.rejected`).
REJECT_REASONS = (
    "oversized",
    "encoding",
    "unknown_type",
    "wrong_type",
    "decode_error",
    "delete",
    "internal",
)

PROTOBUF_MIME = "application/protobuf"
_DEFAULT_MIME = "zenoh/bytes"  # what Zenoh reports when the publisher set no encoding
_MODES = ("peer", "client", "router")
_HOST = r"\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+"
_ENDPOINT = re.compile(rf"^(?:tcp|tls)/(?P<host>{_HOST}):(?P<port>[0-9]{{1,5}})$")
_LOG_ONCE_LIMIT = 10_000  # distinct (key, reason) pairs remembered for log-once
_TOPIC_CACHE_LIMIT = 10_000

MessageCallback = Callable[[str, Any], object]
RawCallback = Callable[[str, bytes, str, int], object]


def max_payload_from_env() -> int:
    """The payload limit of a bus built without one: ``$DAGCRAFT_MAX_PAYLOAD_BYTES`` or the
    default (64 MiB). A malformed value is an error at start, not a silently open limit."""
    text = os.environ.get(MAX_PAYLOAD_ENV, "").strip()
    if not text:
        return DEFAULT_MAX_PAYLOAD_BYTES
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"{MAX_PAYLOAD_ENV}={text!r} is not a number of bytes") from None
    if value <= 0:
        raise ValueError(f"{MAX_PAYLOAD_ENV}={value} must be positive")
    return value


_warned: set[tuple[str, ...]] = set()
_warned_lock = threading.Lock()


def warn_once(log: logging.Logger, kind: tuple[str, ...], message: str, *args: object) -> bool:
    """Log ``message`` at WARNING the first time ``kind`` is seen in this process; later ones
    are silent (the caller counts them). Returns whether it logged.

    Why: a service that logs every rejected message lets a flood of bad input fill the disk
    and bury the one line that says what is wrong; a counter says how many, the log says what.
    ``kind`` is e.g. ``("learner", key, "rollout")``; at most 10,000 kinds are remembered.
    """
    with _warned_lock:
        if kind in _warned:
            return False
        if len(_warned) < _LOG_ONCE_LIMIT:
            _warned.add(kind)
    log.warning(message + " (logged once; later ones are only counted)", *args)
    return True


class BusClosedError(RuntimeError):
    """Raised when a closed :class:`Bus` is asked to publish or subscribe."""


# --------------------------------------------------------------------------- endpoints


def free_port(host: str = DEFAULT_HOST) -> int:
    """A TCP port that is free on ``host`` right now (bind to port 0, read it, release it).

    Zenoh cannot report the port of a ``:0`` listener, so callers pick one here first. The port
    is released before returning; another process could take it in between (rare on loopback).
    """
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host.strip("[]"), 0))
        return int(s.getsockname()[1])


def check_endpoint(ep: str) -> str:
    """Return ``ep`` if it is ``tcp/HOST:PORT`` or ``tls/HOST:PORT`` (port 1-65535), else raise
    ``ValueError`` (``tls/`` needs the ``transport/link/tls`` settings, see deploy/zenoh/secure).

    HOST is an IPv4 address, a host name or a bracketed IPv6 address. Other protocols
    (``udp/``, ``quic/`` ...), port 0 (Zenoh cannot report the port it picked: use
    :func:`free_port`) and Zenoh's endpoint options (``#...``, ``?...``) are refused.
    """
    if not isinstance(ep, str):
        raise ValueError(f"endpoint {ep!r} is not a string of the form tcp/HOST:PORT")
    m = _ENDPOINT.match(ep)
    if m is None:
        raise ValueError(
            f"endpoint {ep!r} is not of the form tcp/HOST:PORT (e.g. tcp/{DEFAULT_HOST}:7447)"
        )
    port = int(m["port"])
    if not 1 <= port <= 65535:
        raise ValueError(
            f"endpoint {ep!r}: port must be 1-65535 (pick a free one with free_port(), "
            "Zenoh cannot report the port of a :0 listener)"
        )
    host = m["host"]
    if host.startswith("["):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError as e:
            raise ValueError(f"endpoint {ep!r}: {host} is not an IPv6 address") from e
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError as e:
            raise ValueError(f"endpoint {ep!r}: {host} is not an IPv4 address") from e
    return ep


def endpoint(port: int, host: str = DEFAULT_HOST) -> str:
    """The endpoint ``tcp/HOST:PORT`` (validated); IPv6 hosts are bracketed."""
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return check_endpoint(f"tcp/{host}:{int(port)}")


def is_loopback(ep: str) -> bool:
    """Whether the endpoint ``tcp/HOST:PORT`` names this host (localhost or a loopback IP)."""
    host = ep[len("tcp/") : ep.rindex(":")].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _endpoints(values: Iterable[str | int], what: str) -> list[str]:
    if isinstance(values, str | int):
        raise ValueError(f"{what} must be a list of endpoints, not {values!r}")
    return [endpoint(v) if isinstance(v, int) else check_endpoint(v) for v in values]


# --------------------------------------------------------------------------- configs


def _deep_merge(base: dict[str, Any], extra: Mapping[str, Any]) -> None:
    for raw_key, value in extra.items():
        parts = [p for p in str(raw_key).split("/") if p]
        if not parts:
            raise ValueError(f"empty config key {raw_key!r} in extra")
        node = base
        for p in parts[:-1]:
            child = node.get(p)
            if not isinstance(child, dict):
                child = node[p] = {}
            node = child
        last = parts[-1]
        if isinstance(value, Mapping) and isinstance(node.get(last), dict):
            _deep_merge(node[last], value)
        else:
            node[last] = copy.deepcopy(value)


def config_dict(
    *,
    mode: str = "peer",
    listen: Iterable[str | int] = (),
    connect: Iterable[str | int] = (),
    extra: Mapping[str, Any] | None = None,
    gossip: bool = False,
    connect_timeout_s: float | None = None,
) -> dict[str, Any]:
    """The Zenoh 1.10 config of a dagcraft session as a plain dict (see :func:`zenoh_config`)."""
    if mode not in _MODES:
        raise ValueError(f"mode {mode!r} is not one of {', '.join(_MODES)}")
    cfg: dict[str, Any] = {
        "mode": mode,
        "listen": {"endpoints": _endpoints(listen, "listen")},
        "connect": {
            "endpoints": _endpoints(connect, "connect"),
            # Retry quickly while a router comes up (Zenoh's default starts at 1 s).
            "retry": {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2},
        },
        "scouting": {
            # No multicast scouting at all: without it the default open() also waits 500 ms
            # for scouting replies that cannot come, hence delay 0.
            "delay": 0,
            "multicast": {"enabled": False},
            "gossip": {"enabled": bool(gossip)},
        },
        # Stamp what we publish, so recorders get the publisher's clock (HLC, unix-epoch ns).
        "timestamping": {"enabled": True},
        # A stalled subscriber slows its publishers down rather than lose its link (BLOCK_WAIT_S)
        "transport": {"link": {"tx": {"queue": {"congestion_control": {
            "block": {"wait_before_close": round(BLOCK_WAIT_S * 1e6)}}}}}},
    }  # fmt: skip
    if gossip:
        cfg["scouting"]["gossip"]["multihop"] = False
    if connect_timeout_s is not None:
        cfg["connect"]["timeout_ms"] = max(1, round(connect_timeout_s * 1000))
    if extra:
        _deep_merge(cfg, extra)
    _check_config(cfg)
    return cfg


def _check_config(cfg: dict[str, Any]) -> None:
    """Enforce the network rule on a (possibly ``extra``-modified) config dict."""
    if cfg.get("mode") not in _MODES:
        raise ValueError(f"mode {cfg.get('mode')!r} is not one of {', '.join(_MODES)}")
    eps: dict[str, list[str]] = {}
    for section in ("listen", "connect"):
        values = cfg.get(section, {}).get("endpoints")
        if not isinstance(values, list):
            raise ValueError(f"{section}/endpoints must be a list of tcp/HOST:PORT endpoints")
        eps[section] = [check_endpoint(v) for v in values]
    scouting = cfg.get("scouting", {})
    if scouting.get("multicast", {}).get("enabled") is not False:
        raise ValueError("scouting/multicast/enabled must stay false")
    gossip = scouting.get("gossip", {})
    if gossip.get("enabled") is not False:
        if gossip.get("multihop") is not False:
            raise ValueError("gossip scouting may only be enabled with multihop=false")
        outside = [ep for ep in eps["listen"] if not is_loopback(ep)]
        if outside:
            raise ValueError(
                f"gossip scouting would advertise non-loopback listeners {outside}; "
                "enable gossip only with loopback listen endpoints"
            )
    if cfg["mode"] == "router" and not eps["listen"]:
        raise ValueError("a router needs at least one listen endpoint")
    if cfg["mode"] == "client" and not eps["connect"]:
        raise ValueError("a client needs at least one connect endpoint (its router)")


def config_json(
    *,
    mode: str = "peer",
    listen: Iterable[str | int] = (),
    connect: Iterable[str | int] = (),
    extra: Mapping[str, Any] | None = None,
    gossip: bool = False,
    connect_timeout_s: float | None = None,
) -> str:
    """The config of :func:`zenoh_config` as JSON text (valid JSON5), e.g. for ``zenohd -c``."""
    cfg = config_dict(
        mode=mode,
        listen=listen,
        connect=connect,
        extra=extra,
        gossip=gossip,
        connect_timeout_s=connect_timeout_s,
    )
    return json.dumps(cfg, indent=2) + "\n"


def zenoh_config(
    *,
    mode: str = "peer",
    listen: Iterable[str | int] = (),
    connect: Iterable[str | int] = (),
    extra: Mapping[str, Any] | None = None,
    gossip: bool = False,
    connect_timeout_s: float | None = None,
) -> zenoh.Config:
    """A ``zenoh.Config`` that keeps to the network rule.

    Args:
        mode: ``"peer"``, ``"client"`` or ``"router"``.
        listen: endpoints to listen on (routers; peers of a gossip mesh), ``tcp/HOST:PORT``
            strings or bare ports (``tcp/127.0.0.1:PORT``). Nothing else is listened on.
        connect: endpoints to connect to (the router), same forms.
        extra: more settings merged in last, as nested dicts or slash paths in Zenoh 1.10's key
            names (``{"transport/link/tx/queue/congestion_control/block/wait_before_close":
            1000}``). It cannot turn multicast on or add invalid endpoints (``ValueError``).
        gossip: enable gossip scouting (``multihop=false``); only with loopback listeners.
            Needed for peers to find each other through a router.
        connect_timeout_s: ``connect/timeout_ms``: how long ``open()`` keeps trying the connect
            endpoints (a client fails after it).

    Multicast scouting is always off, gossip off unless asked, the scouting delay 0 and
    timestamping on. Raises ``ValueError`` for a malformed endpoint or forbidden setting.
    """
    text = config_json(
        mode=mode,
        listen=listen,
        connect=connect,
        extra=extra,
        gossip=gossip,
        connect_timeout_s=connect_timeout_s,
    )
    try:
        return zenoh.Config.from_json5(text)
    except zenoh.ZError as e:
        raise ValueError(f"Zenoh rejected the config: {e}") from e


def _file_endpoints(value: Any, what: str, path: str) -> list[str]:
    """Endpoints of a loaded config: a list, or Zenoh's per-mode dict of lists."""
    if value is None:
        return []
    values = [v for vs in value.values() for v in vs] if isinstance(value, dict) else value
    if not isinstance(values, list):
        raise ValueError(f"{path}: {what} must be a list of tcp/tls HOST:PORT endpoints")
    try:
        return [check_endpoint(v) for v in values]
    except ValueError as e:
        raise ValueError(f"{path}: {what}: {e}") from None


def load_config_file(
    path: str | os.PathLike[str],
    *,
    timeout_s: float | None = None,
    modes: tuple[str, ...] = ("client", "peer"),
) -> zenoh.Config:
    """A Zenoh config file (JSON5, e.g. ``deploy/zenoh/secure/client-sim.json5``: TLS,
    user/password) for a dagcraft session, held to the network rule.

    Refused (``ValueError`` naming the file and key, never its secrets): a file Zenoh cannot
    parse, one that does not set ``scouting/multicast/enabled`` to ``false`` (Zenoh's default is
    on), a mode not in ``modes`` (client/peer for a service; ``dagcraft router`` passes
    ``("router",)``), a client without connect endpoints, a router without listen endpoints,
    an endpoint other
    than ``tcp/``/``tls/HOST:PORT``, gossip without ``multihop: false``. ``timeout_s`` becomes
    ``connect/timeout_ms`` when the file sets none (how long open() keeps trying the router).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"Zenoh config file {path} does not exist")
    try:
        cfg = zenoh.Config.from_file(path)
    except zenoh.ZError as e:
        raise ValueError(f"{path}: Zenoh rejected the config: {e}") from None

    def get(key: str) -> Any:
        return json.loads(cfg.get_json(key))

    if get("scouting/multicast/enabled") is not False:
        raise ValueError(f"{path}: scouting/multicast/enabled must be set to false")
    gossip = get("scouting/gossip") or {}
    if gossip.get("enabled") is not False and gossip.get("multihop") is not False:
        raise ValueError(f"{path}: scouting/gossip: disable it, or set multihop to false")
    mode = get("mode")
    if mode not in modes:
        raise ValueError(f"{path}: mode must be {' or '.join(map(repr, modes))} here, "
                         f"not {mode!r}")  # fmt: skip
    connect = _file_endpoints(get("connect/endpoints"), "connect/endpoints", path)
    listen = _file_endpoints(get("listen/endpoints"), "listen/endpoints", path)
    if mode == "client" and not connect:
        raise ValueError(f"{path}: a client needs connect/endpoints (its router)")
    if mode == "router" and not listen:
        raise ValueError(f"{path}: a router needs listen/endpoints")
    if timeout_s is not None and get("connect/timeout_ms") is None:
        cfg.insert_json5("connect/timeout_ms", str(max(1, round(timeout_s * 1000))))
    return cfg


# --------------------------------------------------------------------------- helpers


def wait_for(predicate: Callable[[], object], timeout_s: float, interval_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it is truthy (True) or ``timeout_s`` passed (False)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return bool(predicate())
        time.sleep(min(interval_s, remaining))


_ENCODINGS: dict[str, zenoh.Encoding] = {}


def encoding_for(message_type: str) -> zenoh.Encoding:
    """``application/protobuf;<message_type>``, the encoding every dagcraft payload carries."""
    enc = _ENCODINGS.get(message_type)
    if enc is None:
        enc = zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(message_type)
        if len(_ENCODINGS) < 1024:
            _ENCODINGS[message_type] = enc
    return enc


@dataclass(frozen=True)
class _QoS:
    congestion_control: zenoh.CongestionControl
    reliability: zenoh.Reliability
    express: bool


def qos_for(topic: Topic | None) -> dict[str, Any]:
    """Publisher QoS of a topic: reliable -> RELIABLE + BLOCK, else BEST_EFFORT + DROP.

    Keys of no topic are treated as reliable. Returns the keyword arguments of
    ``Session.declare_publisher``.
    """
    q = _qos(topic)
    return {
        "congestion_control": q.congestion_control,
        "reliability": q.reliability,
        "express": q.express,
    }


def _qos(topic: Topic | None) -> _QoS:
    reliable = True if topic is None else topic.reliable
    return _QoS(
        congestion_control=zenoh.CongestionControl.BLOCK
        if reliable
        else zenoh.CongestionControl.DROP,
        reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
        express=False if topic is None else topic.express,
    )


def _check_key(key: str, *, wildcards: bool) -> str:
    if not isinstance(key, str) or not key:
        raise ValueError(f"key expression {key!r} must be a non-empty string")
    if not wildcards and ("*" in key or "$" in key):
        raise ValueError(f"cannot publish on {key!r}: a publication key has no wildcards")
    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError as e:
        raise ValueError(f"invalid key expression {key!r}: {e}") from e
    return key


def _open(config: zenoh.Config, what: str) -> zenoh.Session:
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        raise ConnectionError(f"could not open the Zenoh {what}: {e}") from e


# --------------------------------------------------------------------------- router


class Router:
    """A Zenoh router in this process (a session in ``router`` mode) on one TCP endpoint.

    ``Router()`` listens on ``tcp/127.0.0.1:<free port>``; ``Router(7447)`` on a fixed port;
    ``Router(listen="tcp/0.0.0.0:7447")`` on any endpoint (a container's router, no gossip);
    ``Router(config=load_config_file(path, modes=("router",)))`` from a checked file.
    Gossip scouting is on (multihop off) when the host is loopback, so peer-mode buses can find
    each other through it; client-mode buses need no gossip.
    """

    def __init__(
        self,
        port: int | None = None,
        *,
        host: str = DEFAULT_HOST,
        gossip: bool | None = None,
        extra: Mapping[str, Any] | None = None,
        listen: str | None = None,
        config: zenoh.Config | None = None,
    ) -> None:
        if config is not None:  # a checked file (load_config_file(..., modes=("router",)))
            self.endpoint = _file_endpoints(
                json.loads(config.get_json("listen/endpoints")), "listen/endpoints", "config"
            )[0]
            self.config_text = str(config)
        else:
            if listen is not None:  # "tcp/HOST:PORT"
                self.endpoint = check_endpoint(listen)
            else:
                self.endpoint = endpoint(int(port) if port else free_port(host), host)
            if gossip is None:
                gossip = is_loopback(self.endpoint)
            self.config_text = config_json(
                mode="router", listen=[self.endpoint], gossip=gossip, extra=extra
            )
            config = zenoh.Config.from_json5(self.config_text)
        self.port: int = int(self.endpoint.rsplit(":", 1)[1])
        self._session: zenoh.Session | None = _open(config, f"router on {self.endpoint}")
        logger.debug("Zenoh router listening on %s", self.endpoint)

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise BusClosedError(f"router on {self.endpoint} is closed")
        return self._session

    @property
    def closed(self) -> bool:
        return self._session is None

    def close(self) -> None:
        """Close the router session (idempotent)."""
        session, self._session = self._session, None
        if session is not None:
            try:
                session.close()
            except zenoh.ZError as e:  # pragma: no cover - already closed by Zenoh
                logger.debug("closing router %s: %s", self.endpoint, e)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Router({self.endpoint!r}{', closed' if self.closed else ''})"


# --------------------------------------------------------------------------- bus


class Subscription:
    """Handle of one :meth:`Bus.subscribe` / :meth:`Bus.subscribe_raw`; ``close()`` ends it."""

    def __init__(self, bus: Bus, key_expr: str, subscriber: zenoh.Subscriber) -> None:
        self.key_expr = key_expr
        self._bus = bus
        self._subscriber: zenoh.Subscriber | None = subscriber

    @property
    def closed(self) -> bool:
        return self._subscriber is None

    def close(self) -> None:
        """Undeclare the subscriber (idempotent); its callback is not called afterwards."""
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            self._bus._forget(self)
            _undeclare(sub, f"subscriber {self.key_expr}")

    def __repr__(self) -> str:
        return f"Subscription({self.key_expr!r}{', closed' if self.closed else ''})"


def _undeclare(entity: Any, what: str) -> None:
    try:
        entity.undeclare()
    except (zenoh.ZError, RuntimeError) as e:  # already undeclared, the session is gone, or
        # zenoh-python's "Already borrowed" while a put on another thread still holds it
        logger.debug("undeclaring %s: %s", what, e)


class Bus:
    """A Zenoh session that publishes and subscribes dagcraft protobuf messages.

    Open one with :meth:`connect` (the usual way) or from a config made by
    :func:`zenoh_config`. See the module docstring for encodings, QoS and rejection.
    """

    def __init__(
        self,
        config: zenoh.Config,
        *,
        max_payload_bytes: int | None = None,
        name: str = "bus",
    ) -> None:
        if not isinstance(config, zenoh.Config):
            raise TypeError("Bus needs a zenoh.Config built by dagcraft.bus.zenoh_config()")
        if max_payload_bytes is None:
            max_payload_bytes = max_payload_from_env()
        if max_payload_bytes <= 0:
            raise ValueError("max_payload_bytes must be positive")
        self.name = name
        self.max_payload_bytes = int(max_payload_bytes)
        self._lock = threading.Lock()
        self._closed = False
        self._publishers: dict[str, tuple[zenoh.Publisher, str | None]] = {}
        self._subscriptions: list[Subscription] = []
        self._published: dict[str, list[int]] = {}
        self._received: dict[str, list[int]] = {}
        self._rejected: dict[str, int] = {}
        self._rejected_by_key: dict[str, int] = {}
        self._callback_errors = 0
        self._callback_errors_by_key: dict[str, int] = {}
        self._logged: set[tuple[str, str]] = set()
        self._topics: dict[str, Topic | None] = {}
        self._flushes = 0
        # (up, wall ns) of each router link opened or closed, in order, until read: a link that
        # closes and reopens between two polls of routers() is still seen (router_events)
        self._router_events: collections.deque[tuple[bool, int]] = collections.deque(maxlen=1024)
        self._session: zenoh.Session = _open(config, f"session ({name})")
        self._transport_listener = self._session.info.declare_transport_events_listener(
            self._on_transport
        )

    # ----------------------------------------------------------------- opening

    @classmethod
    def connect(
        cls,
        router: str | int,
        mode: Literal["client", "peer"] = "client",
        *,
        timeout_s: float = 5.0,
        listen: Iterable[str | int] | None = None,
        max_payload_bytes: int | None = None,
        extra: Mapping[str, Any] | None = None,
        name: str | None = None,
        config_file: str | os.PathLike[str] | None = None,
    ) -> Bus:
        """Open a bus connected to the router at ``router`` (``tcp/HOST:PORT`` or a port).

        ``config_file``: open the bus from that Zenoh config file instead (multi-host: TLS,
        user/password; see :func:`load_config_file`, which holds it to the network rule);
        its endpoints name the router, ``router``, ``mode``, ``listen`` and ``extra`` are
        ignored. A refused login or an unreachable router is a ``ConnectionError`` naming the
        file and its endpoints (never the password).

        ``client`` (default): all traffic goes through the router; Zenoh retries the connection
        for ``timeout_s`` (the router may still be starting) and a ``ConnectionError`` names the
        endpoint when none answers. ``peer``: the bus also listens (``listen``, default a free
        loopback port) and, with gossip, connects directly to the other peers the router knows;
        it waits up to ``timeout_s`` for the router link, then raises ``ConnectionError``.
        """
        if config_file is not None:
            if timeout_s <= 0:
                raise ValueError("timeout_s must be positive")
            config = load_config_file(config_file, timeout_s=timeout_s)
            eps = ", ".join(json.loads(config.get_json("connect/endpoints")) or []) or "-"
            label = name or f"file:{os.fspath(config_file)}"
            try:
                return cls(config, max_payload_bytes=max_payload_bytes, name=label)
            except ConnectionError as e:
                raise ConnectionError(
                    f"could not connect with Zenoh config {os.fspath(config_file)} to {eps} "
                    f"within {timeout_s:g} s: no router answered, or it refused the login "
                    f"(user/password) or the TLS handshake ({e.__cause__ or e})"
                ) from e
        ep = endpoint(router) if isinstance(router, int) else check_endpoint(router)
        if mode not in ("client", "peer"):
            raise ValueError(f"mode {mode!r} is not 'client' or 'peer'")
        if timeout_s <= 0:
            raise ValueError("timeout_s must be positive")
        label = name or f"{mode}->{ep}"
        if mode == "client":
            config = zenoh_config(
                mode="client", connect=[ep], extra=extra, connect_timeout_s=timeout_s
            )
            try:
                return cls(config, max_payload_bytes=max_payload_bytes, name=label)
            except ConnectionError as e:
                raise ConnectionError(
                    f"no Zenoh router answered at {ep} within {timeout_s:g} s ({e.__cause__ or e})"
                ) from e
        listens = _endpoints(listen, "listen") if listen is not None else [endpoint(free_port())]
        gossip = bool(listens) and all(is_loopback(x) for x in listens)
        config = zenoh_config(mode="peer", listen=listens, connect=[ep], extra=extra, gossip=gossip)
        bus = cls(config, max_payload_bytes=max_payload_bytes, name=label)
        if not wait_for(lambda: bus._session.info.routers_zid(), timeout_s, 0.005):
            bus.close()
            raise ConnectionError(f"no Zenoh router answered at {ep} within {timeout_s:g} s")
        return bus

    @property
    def session(self) -> zenoh.Session:
        """The underlying session (for queryables, liveliness ...); closed with the bus."""
        return self._session

    @property
    def closed(self) -> bool:
        return self._closed

    def routers(self) -> int:
        """How many Zenoh routers this session is connected to now (0 during a router outage:
        Zenoh retries by itself and re-declares the subscriptions when one is back)."""
        return self._linked(lambda info: info.routers_zid())

    def peers(self) -> int:
        """How many Zenoh peers this session has a direct link to now (peer mode: the other
        services the router introduced; a client has none)."""
        return self._linked(lambda info: info.peers_zid())

    def _linked(self, zids) -> int:
        """How many ids ``zids(session.info)`` lists now; 0 once the bus is closed or closing."""
        if self._closed:
            return 0
        try:
            return len(zids(self._session.info))
        except zenoh.ZError:  # closing
            return 0

    def _on_transport(self, event: zenoh.TransportEvent) -> None:
        if event.transport.whatami == zenoh.WhatAmI.ROUTER:
            self._router_events.append((event.kind == zenoh.SampleKind.PUT, time.time_ns()))

    def router_events(self) -> list[tuple[bool, int]]:
        """The router links opened (``True``) and closed (``False``) since the last call, with
        the wall time (ns) Zenoh reported each, oldest first (the last 1,024 at most). A router
        that restarts between two polls of :meth:`routers` shows here as a close, then an open."""
        out = []
        while self._router_events:
            out.append(self._router_events.popleft())
        return out

    # ----------------------------------------------------------------- publishing

    def publish(self, key: str, msg: Message) -> int:
        """Publish a protobuf message on ``key``; returns the payload size in bytes.

        Raises ``TypeError`` when ``key`` belongs to a topic of another message type,
        ``ValueError`` for a bad key or a payload over ``max_payload_bytes``.
        """
        if not isinstance(msg, Message):
            raise TypeError(f"publish({key!r}): {type(msg).__name__} is not a protobuf message")
        type_name = msg.DESCRIPTOR.full_name
        topic = self._topic(key)
        if topic is not None and topic.message != type_name:
            raise TypeError(
                f"publish({key!r}): topic {topic.name!r} carries {topic.message}, not {type_name}"
            )
        return self._put(key, msg.SerializeToString(), type_name, topic)

    def publish_raw(self, key: str, payload: bytes, message_type: str) -> int:
        """Publish already-serialized bytes (replay) with the encoding naming ``message_type``.

        Not checked against the topic: subscribers reject what does not fit.
        """
        if not isinstance(message_type, str) or not message_type or ";" in message_type:
            raise ValueError(f"publish_raw({key!r}): bad message type {message_type!r}")
        return self._put(key, bytes(payload), message_type, self._topic(key))

    def _put(self, key: str, payload: bytes, message_type: str, topic: Topic | None) -> int:
        size = len(payload)
        if size > self.max_payload_bytes:
            raise ValueError(
                f"publish({key!r}): payload of {size} bytes exceeds max_payload_bytes "
                f"({self.max_payload_bytes})"
            )
        pub, default_type = self._publisher(key, topic, message_type)
        try:
            if default_type == message_type:
                pub.put(payload)
            else:
                pub.put(payload, encoding=encoding_for(message_type))
        except zenoh.ZError as e:
            if self._closed:
                raise BusClosedError(f"{self.name} is closed") from e
            raise RuntimeError(f"publish({key!r}) failed: {e}") from e
        with self._lock:
            c = self._published.get(key)
            if c is None:
                c = self._published[key] = [0, 0]
            c[0] += 1
            c[1] += size
        return size

    def _publisher(
        self, key: str, topic: Topic | None, message_type: str | None
    ) -> tuple[zenoh.Publisher, str | None]:
        cached = self._publishers.get(key)
        if cached is not None:
            return cached
        if self._closed:
            raise BusClosedError(f"{self.name} is closed")
        _check_key(key, wildcards=False)
        default_type = topic.message if topic is not None else message_type
        enc = encoding_for(default_type) if default_type else zenoh.Encoding.APPLICATION_PROTOBUF
        # Declared outside the lock (Zenoh may call back into Python meanwhile).
        try:
            pub = self._session.declare_publisher(key, encoding=enc, **qos_for(topic))
        except zenoh.ZError as e:
            if self._closed:
                raise BusClosedError(f"{self.name} is closed") from e
            raise RuntimeError(f"declaring a publisher on {key!r} failed: {e}") from e
        with self._lock:
            closed = self._closed
            existing = None if closed else self._publishers.setdefault(key, (pub, default_type))
        if existing is not None and existing[0] is pub:
            return existing
        _undeclare(pub, f"publisher {key}")  # the bus closed meanwhile, or another thread won
        if existing is None:
            raise BusClosedError(f"{self.name} is closed")
        return existing

    def has_subscribers(self, key: str) -> bool:
        """Whether some subscriber anywhere matches ``key`` (Zenoh's matching status)."""
        pub, _ = self._publisher(key, self._topic(key), None)
        return bool(pub.matching_status.matching)  # a MatchingStatus object, not a bool

    def wait_for_subscribers(self, key: str, timeout_s: float) -> bool:
        """Wait until :meth:`has_subscribers` (e.g. before a first latched message)."""
        return wait_for(lambda: self.has_subscribers(key), timeout_s, 0.005)

    # ----------------------------------------------------------------- subscribing

    def subscribe(
        self, keyexpr: str, callback: MessageCallback, *, decode: bool = True
    ) -> Subscription:
        """Call ``callback(key, message)`` for every valid sample matching ``keyexpr``.

        With ``decode=False`` the callback gets the validated payload bytes instead of the
        message (same checks, no parsing). Rejected samples never reach the callback.
        """

        def handler(sample: zenoh.Sample) -> None:
            self._on_sample(sample, callback, decode)

        return self._declare(keyexpr, handler)

    def subscribe_raw(self, keyexpr: str, callback: RawCallback) -> Subscription:
        """Call ``callback(key, payload, schema, timestamp_ns)`` for every sample (recorder).

        ``schema`` is the encoding's schema (the message's full name), or the key's topic type
        when the publisher set none, or ``""``. ``timestamp_ns`` is the sample's Zenoh timestamp
        (unix-epoch ns; set by the publisher or the router), else the receive time. Only
        oversized payloads and DELETE samples are rejected.
        """

        def handler(sample: zenoh.Sample) -> None:
            self._on_raw_sample(sample, callback)

        return self._declare(keyexpr, handler)

    def _declare(self, keyexpr: str, handler: Callable[[zenoh.Sample], None]) -> Subscription:
        _check_key(keyexpr, wildcards=True)
        if self._closed:
            raise BusClosedError(f"{self.name} is closed")
        try:
            sub = self._session.declare_subscriber(keyexpr, handler)
        except zenoh.ZError as e:
            if self._closed:
                raise BusClosedError(f"{self.name} is closed") from e
            raise RuntimeError(f"subscribing to {keyexpr!r} failed: {e}") from e
        subscription = Subscription(self, keyexpr, sub)
        with self._lock:
            closed = self._closed
            if not closed:
                self._subscriptions.append(subscription)
        if closed:
            subscription.close()
            raise BusClosedError(f"{self.name} is closed")
        return subscription

    def _forget(self, subscription: Subscription) -> None:
        with self._lock:
            if subscription in self._subscriptions:
                self._subscriptions.remove(subscription)

    def _topic(self, key: str) -> Topic | None:
        try:
            return self._topics[key]
        except KeyError:
            pass
        topic = topic_of(key)
        if len(self._topics) >= _TOPIC_CACHE_LIMIT:
            self._topics.clear()
        self._topics[key] = topic
        return topic

    def _resolve_type(self, key: str, encoding: str) -> tuple[str, str | None]:
        """(message type, None) for a usable sample, or ("", reject reason)."""
        mime, _, schema = encoding.partition(";")
        if mime != PROTOBUF_MIME and not (mime == _DEFAULT_MIME and not schema):
            return "", "encoding"
        topic = self._topic(key)
        if not schema:
            if topic is None:
                return "", "unknown_type"
            schema = topic.message
        if schema not in MESSAGE_TYPES:
            return "", "unknown_type"
        if topic is not None and schema != topic.message:
            return "", "wrong_type"
        return schema, None

    def _on_sample(self, sample: zenoh.Sample, callback: MessageCallback, decode: bool) -> None:
        # Runs on a Zenoh thread: nothing may escape.
        key = "?"
        try:
            if self._closed:
                return
            key = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT:
                self._reject(key, "delete", "DELETE sample")
                return
            size = len(sample.payload)
            if size > self.max_payload_bytes:
                self._reject(key, "oversized", f"{size} bytes > {self.max_payload_bytes}")
                return
            encoding = str(sample.encoding)
            type_name, reason = self._resolve_type(key, encoding)
            if reason is not None:
                self._reject(key, reason, f"encoding {encoding!r}")
                return
            payload = sample.payload.to_bytes()
            message: Any = payload
            if decode:
                try:
                    message = MESSAGE_TYPES[type_name].FromString(payload)
                except Exception as e:  # DecodeError, RuntimeError from upb, ...
                    self._reject(key, "decode_error", f"{type_name}: {e}")
                    return
            self._count_received(key, size)
        except Exception:
            self._reject(key, "internal", "unexpected error", exc_info=True)
            return
        self._call(key, callback, message)

    def _on_raw_sample(self, sample: zenoh.Sample, callback: RawCallback) -> None:
        key = "?"
        try:
            if self._closed:
                return
            key = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT:
                self._reject(key, "delete", "DELETE sample")
                return
            size = len(sample.payload)
            if size > self.max_payload_bytes:
                self._reject(key, "oversized", f"{size} bytes > {self.max_payload_bytes}")
                return
            _, _, schema = str(sample.encoding).partition(";")
            if not schema:
                topic = self._topic(key)
                schema = topic.message if topic is not None else ""
            ts = sample.timestamp
            stamp_ns = ts.get_time_as_ntp64().as_nanos() if ts is not None else time.time_ns()
            payload = sample.payload.to_bytes()
            self._count_received(key, size)
        except Exception:
            self._reject(key, "internal", "unexpected error", exc_info=True)
            return
        self._call(key, callback, payload, schema, stamp_ns)

    def _call(self, key: str, callback: Callable[..., object], *args: Any) -> None:
        try:
            callback(key, *args)
        except Exception:
            with self._lock:
                self._callback_errors += 1
                self._callback_errors_by_key[key] = self._callback_errors_by_key.get(key, 0) + 1
                first = self._log_once(key, "callback")
            if self._closed:
                logger.debug(
                    "%s: callback for %s raised during close", self.name, key, exc_info=True
                )
            elif first:
                logger.exception(
                    "%s: subscriber callback raised on %s (logged once per key; the "
                    "subscriber keeps running)",
                    self.name,
                    key,
                )

    def _count_received(self, key: str, size: int) -> None:
        with self._lock:
            c = self._received.get(key)
            if c is None:
                c = self._received[key] = [0, 0]
            c[0] += 1
            c[1] += size

    def _reject(self, key: str, reason: str, detail: str, *, exc_info: bool = False) -> None:
        try:
            with self._lock:
                self._rejected[reason] = self._rejected.get(reason, 0) + 1
                self._rejected_by_key[key] = self._rejected_by_key.get(key, 0) + 1
                first = self._log_once(key, reason)
            if first:
                logger.warning(
                    "%s: rejected a sample on %s (%s: %s); logged once per key and reason",
                    self.name,
                    key,
                    reason,
                    detail,
                    exc_info=exc_info,
                )
        except Exception:  # pragma: no cover - logging itself failed
            pass

    def _log_once(self, key: str, reason: str) -> bool:
        """Call with the lock held: True the first time (key, reason) is seen."""
        pair = (key, reason)
        if pair in self._logged:
            return False
        if len(self._logged) < _LOG_ONCE_LIMIT:
            self._logged.add(pair)
            return True
        return False

    # ----------------------------------------------------------------- metrics

    @property
    def rejected(self) -> dict[str, int]:
        """Rejected samples by reason (a copy); see :data:`REJECT_REASONS`."""
        with self._lock:
            return dict(self._rejected)

    @property
    def callback_errors(self) -> int:
        """How many times a subscriber callback raised."""
        with self._lock:
            return self._callback_errors

    def stats(self) -> dict[str, Any]:
        """A snapshot of the counters, for metrics::

        {"published": {key: {"messages": n, "bytes": b}}, "received": {...},
         "rejected": {reason: n}, "rejected_by_key": {key: n},
         "callback_errors": n, "callback_errors_by_key": {key: n}}

        ``received`` counts samples delivered to a callback, once per matching subscription.
        """
        with self._lock:
            return {
                "published": {
                    k: {"messages": m, "bytes": b} for k, (m, b) in self._published.items()
                },
                "received": {
                    k: {"messages": m, "bytes": b} for k, (m, b) in self._received.items()
                },
                "rejected": dict(self._rejected),
                "rejected_by_key": dict(self._rejected_by_key),
                "callback_errors": self._callback_errors,
                "callback_errors_by_key": dict(self._callback_errors_by_key),
            }

    # ----------------------------------------------------------------- closing

    def flush(self, timeout_s: float = FLUSH_TIMEOUT_S) -> bool:
        """Wait until the router has taken in everything this bus published (True), or
        ``timeout_s`` passed / no router is connected (False).

        Zenoh has no flush call, and closing a session drops what still waits in its send queue
        (measured: a replay of 200 messages closed straight after the last put lost the last 64,
        1 run in 60). So this sends a query on :data:`~dagcraft.topics.FLUSH`, which nothing
        answers: the query travels behind the earlier puts on the same link and priority, and
        the router's final "no replies" comes back only after it has routed them. What the
        router then forwards to subscribers is its business (it stays up).
        """
        if self._closed or not self.routers():
            return False
        with self._lock:
            self._flushes += 1
            key = f"{FLUSH}/{self._session.zid()}/{self._flushes}"
        t0 = time.monotonic()
        try:
            for _ in self._session.get(key, timeout=float(timeout_s)):
                pass  # nothing replies: the loop ends when the query is final or timed out
        except zenoh.ZError as e:  # closing meanwhile
            logger.debug("flushing %s: %s", self.name, e)
            return False
        return time.monotonic() - t0 < timeout_s  # final before the timeout: the router answered

    def close_subscriptions(self) -> None:
        """Undeclare every subscriber (waiting for running callbacks) but keep publishing:
        a service calls this before its final heartbeat, so the counters it reports include
        every message its callbacks published."""
        with self._lock:
            subscriptions, self._subscriptions = self._subscriptions, []
        for s in subscriptions:
            s.close()

    def close(self) -> None:
        """Flush what this bus published (:meth:`flush`), undeclare every subscriber and
        publisher and close the session (idempotent)."""
        with self._lock:
            if self._closed:
                return
            published = bool(self._published)
        if published:
            self.flush()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subscriptions, self._subscriptions = self._subscriptions, []
            publishers = list(self._publishers.items())
            self._publishers = {}
        # Outside the lock: undeclaring waits for running callbacks, which take the lock.
        for s in subscriptions:
            s.close()
        for key, (pub, _) in publishers:
            _undeclare(pub, f"publisher {key}")
        _undeclare(self._transport_listener, "transport events listener")
        try:
            self._session.close()
        except zenoh.ZError as e:  # pragma: no cover
            logger.debug("closing %s: %s", self.name, e)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Bus({self.name!r}{', closed' if self._closed else ''})"
