"""The live dashboard: a web page on 127.0.0.1 fed by the monitor (or by a recording).

:class:`DashboardState` ingests raw bus samples (what the monitor records, or what an MCAP file
holds) and keeps a small in-memory picture of the run: per-update training curves (per-subtask
completion, goal rate, reward, KL max against the KL target, TD-error variance per agent,
losses), the Mixing Board's weight vector over time, the current option of each agent in the
first few envs, the commander's decision log with its reasoning text, heartbeats, and the last
frames of env 0. Big messages (rollouts, policy weights) are counted, never decoded.

:func:`create_app` is the FastAPI app: ``GET /api/state`` (one JSON object: everything but the
image), ``GET /api/frame.png?seq=N`` (a frame of env 0 rendered with the GIF renderer), ``GET /``
(the page, ``static/index.html``, which polls the API and draws the charts on canvases without
any external script: the machines have no internet). There is no mutating endpoint, so the page
needs no token and other methods get 405 (a control endpoint would have to check
``DAGCRAFT_TOKEN``). :class:`DashboardServer` runs it with uvicorn in a daemon thread.

:func:`feed_recording` feeds the same state from an MCAP file (``dagcraft dashboard FILE.mcap``),
so a finished run looks the same as a live one.
"""

from __future__ import annotations

import collections
import io
import logging
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import uvicorn
from fastapi import FastAPI, Query
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from dagcraft import topics
from dagcraft.proto import pb
from dagcraft.world import WorldSpec, parse_world_text

log = logging.getLogger("dagcraft.dashboard")

DEFAULT_PORT = 9180
STATIC = Path(__file__).resolve().parent / "static"

# TrainingStats fields kept per update (the page's curves), by their names in the API
_STAT_FIELDS = {
    "update": "update", "env_steps": "env_steps", "goal": "goal_success_rate",
    "reward": "mean_episode_return", "kl_max": "approx_kl_max", "kl_mean": "approx_kl_mean",
    "early_stop": "early_stop", "entropy": "entropy", "policy_loss": "policy_loss",
    "value_loss": "value_loss", "sps": "env_steps_per_s", "policy_lag": "policy_lag",
}  # fmt: skip
_KINDS = {v.number: v.name.removeprefix("KIND_").lower()
          for v in pb.CommanderQueryLog.Kind.DESCRIPTOR.values}  # fmt: skip
_STATES = {v.number: v.name.removeprefix("STATE_").lower()
           for v in pb.Heartbeat.State.DESCRIPTOR.values}  # fmt: skip


class _History:
    """A run's per-update rows in bounded memory: every ``stride``-th row is kept, and when
    more than ``max_rows`` are kept every other one is dropped and the stride doubles (so the
    kept rows stay evenly spaced over the whole run); the latest row is always at hand. An
    hour's soak kept all 8,554 rows (+28 MiB/h in the monitor); the page draws 1,500 points."""

    def __init__(self, max_rows: int):
        self.max_rows, self.stride, self.total = max_rows, 1, 0
        self.kept: list[dict[str, Any]] = []
        self.latest: dict[str, Any] | None = None

    def append(self, row: dict[str, Any]) -> None:
        if self.total % self.stride == 0:
            self.kept.append(row)
            if len(self.kept) > self.max_rows:
                self.kept = self.kept[::2]
                self.stride *= 2
        self.total += 1
        self.latest = row

    def rows(self) -> list[dict[str, Any]]:
        """The kept rows, then the latest if it was not kept."""
        if self.latest is not None and (not self.kept or self.kept[-1] is not self.latest):
            return [*self.kept, self.latest]
        return list(self.kept)

    def __len__(self) -> int:
        return self.total


def _thin(values: list, max_points: int) -> list:
    """At most ``max_points`` evenly spaced entries, the last one always kept."""
    if len(values) <= max_points:
        return list(values)
    stride = -(-len(values) // max_points)
    out = values[::stride]
    if out[-1] is not values[-1]:
        out.append(values[-1])
    return out


class DashboardState:
    """What the page shows, built from raw samples; thread-safe (bus threads write, HTTP reads).

    :param spec: the world until the run's WorldSpec message arrives (names, the renderer).
    :param kl_target: the horizontal line of the KL chart (the PPO config's target KL).
    :param envs_shown: the envs whose agents' current options are shown (env ids 0..n-1).
    """

    def __init__(self, spec: WorldSpec, *, run_id: str = "", kl_target: float | None = 0.015,
                 max_points: int = 1500, log_size: int = 200, envs_shown: int = 4,
                 frames_kept: int = 256):  # fmt: skip
        self.spec, self.run_id, self.kl_target = spec, run_id, kl_target
        self.max_points, self.envs_shown = max_points, envs_shown
        self._lock = threading.Lock()
        self._render_lock = threading.Lock()
        self._renderer: Any = None  # the Renderer of self.spec
        self.updates = _History(2 * max_points)
        self.weights = _History(2 * max_points)
        self.decisions: collections.deque[dict[str, Any]] = collections.deque(maxlen=log_size)
        self.decisions_total = 0
        self.options: dict[int, list[int]] = {}  # env id -> option id per agent (-1: none)
        self.frames: collections.deque[tuple[int, pb.Frame]] = collections.deque(maxlen=frames_kept)
        self._frame_seq = 0
        self.episodes: collections.Counter[str] = collections.Counter()
        self.services: dict[str, dict[str, Any]] = {}
        self.messages: collections.Counter[str] = collections.Counter()
        self.errors = 0
        self.latest_ns = 0  # newest publication time seen: the clock of the data (live or replay)
        self._handlers: dict[str, Callable[[bytes], None]] = {
            "dagcraft.v1.WorldSpec": self._on_world,
            "dagcraft.v1.TrainingStats": self._on_stats,
            "dagcraft.v1.WeightVector": self._on_weights,
            "dagcraft.v1.CommanderQueryLog": self._on_query_log,
            "dagcraft.v1.InventoryReport": self._on_report,
            "dagcraft.v1.OptionAssignment": self._on_assignment,
            "dagcraft.v1.EpisodeSummary": self._on_episode,
            "dagcraft.v1.Frame": self._on_frame,
            "dagcraft.v1.Heartbeat": self._on_heartbeat,
        }

    # ---- ingest ------------------------------------------------------------------------------
    def ingest(self, key: str, schema: str, payload: bytes, stamp_ns: int = 0) -> None:
        """One raw sample (the monitor's subscription, or a recorded message). Never raises: a
        bad sample is counted in ``errors`` and dropped (the recording keeps it)."""
        topic = topics.topic_of(key)
        try:
            with self._lock:
                self.messages[topic.name if topic is not None else "other"] += 1
                self.latest_ns = max(self.latest_ns, stamp_ns)
                handler = self._handlers.get(schema)
                if handler is not None:
                    handler(payload)
        except Exception as exc:
            with self._lock:
                self.errors += 1
                first = self.errors == 1
            if first:
                log.warning("dashboard: a %s sample on %s was not usable: %s (logged once)",
                            schema, key, exc)  # fmt: skip

    def _on_world(self, payload: bytes) -> None:
        msg = pb.WorldSpec.FromString(payload)
        if msg.source_yaml:
            self.spec = parse_world_text(msg.source_yaml, f"WorldSpec {msg.name}")
            self._renderer = None

    def _on_stats(self, payload: bytes) -> None:
        msg = pb.TrainingStats.FromString(payload)
        row = {name: getattr(msg, field) for name, field in _STAT_FIELDS.items()}
        row["completion"] = dict(zip(msg.subtasks, msg.completion_rates, strict=False))
        row["td_var"] = list(msg.td_error_var)
        self.updates.append(row)

    def _on_weights(self, payload: bytes) -> None:
        msg = pb.WeightVector.FromString(payload)
        self.weights.append({
            "update": msg.update, "targets": list(msg.subtasks), "weights": list(msg.ema_weights),
            "lambda": msg.shaping_lambda, "trigger": msg.trigger, "rolled_back": msg.rolled_back,
        })  # fmt: skip

    def _on_query_log(self, payload: bytes) -> None:
        msg = pb.CommanderQueryLog.FromString(payload)
        self.decisions_total += 1
        self.decisions.append({
            "n": self.decisions_total, "stamp_ns": msg.header.stamp_ns,
            "kind": _KINDS.get(msg.kind, "unspecified"), "backend": msg.backend,
            "model": msg.model, "latency_s": msg.latency_s, "cache_hit": msg.cache_hit,
            "fallback": msg.fallback, "repaired": msg.repaired, "error": msg.error,
            "reasoning": msg.reasoning, "decision": msg.parsed_json[:500],
            "n_envs": msg.n_envs_served, "n_states": msg.n_states, "request_id": msg.request_id,
        })  # fmt: skip

    def _set_options(self, env_ids, n_agents: int, options, keep_unset: bool) -> None:
        for i, env in enumerate(env_ids):
            if env >= self.envs_shown:
                continue
            row = list(options[i * n_agents : (i + 1) * n_agents])
            old = self.options.get(env, [-1] * n_agents)
            self.options[env] = [o if o >= 0 or not keep_unset else p
                                 for o, p in zip(row, old, strict=False)]  # fmt: skip

    def _on_report(self, payload: bytes) -> None:
        msg = pb.InventoryReport.FromString(payload)
        self._set_options(msg.env_ids, msg.n_agents, msg.options, keep_unset=False)

    def _on_assignment(self, payload: bytes) -> None:
        msg = pb.OptionAssignment.FromString(payload)
        self._set_options(msg.env_ids, msg.n_agents, msg.options, keep_unset=True)  # -1: keep

    def _on_episode(self, payload: bytes) -> None:
        msg = pb.EpisodeSummary.FromString(payload)
        outcome = "goal" if msg.goal > 0 else "game_over" if msg.game_over else "truncated"
        self.episodes["total"] += 1
        self.episodes[outcome] += 1

    def _on_frame(self, payload: bytes) -> None:
        msg = pb.Frame.FromString(payload)
        if msg.env_id != 0:
            return
        self._frame_seq += 1
        self.frames.append((self._frame_seq, msg))
        self.options[0] = list(msg.options)

    def _on_heartbeat(self, payload: bytes) -> None:
        msg = pb.Heartbeat.FromString(payload)
        self.services[msg.service] = {
            "state": _STATES.get(msg.state, "unspecified"), "stamp_ns": msg.header.stamp_ns,
            "policy_version": msg.policy_version, "queue_depth": msg.queue_depth,
            "detail": msg.detail,
        }  # fmt: skip

    # ---- read ----------------------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """Everything the page draws, as plain JSON-able data (long series thinned)."""
        with self._lock:
            spec = self.spec
            rows = _thin(self.updates.rows(), self.max_points)
            weights = _thin(self.weights.rows(), self.max_points)
            series: dict[str, Any] = {name: [r[name] for r in rows] for name in _STAT_FIELDS}
            series["completion"] = {s.name: [r["completion"].get(s.name) for r in rows]
                                    for s in spec.subtasks}  # fmt: skip
            agents = range(spec.n_agents)
            series["td_var"] = [[r["td_var"][a] if a < len(r["td_var"]) else None for r in rows]
                                for a in agents]  # fmt: skip
            names = [o.name for o in spec.options]
            options = [{"env_id": env, "options": [names[o] if 0 <= o < len(names) else "-"
                                                   for o in opts]}
                       for env, opts in sorted(self.options.items())]  # fmt: skip
            services = {name: dict(s, age_s=max(0.0, (self.latest_ns - s["stamp_ns"]) / 1e9))
                        for name, s in sorted(self.services.items())}  # fmt: skip
            frame = None
            if self.frames:
                seq, f = self.frames[-1]
                frame = {"seq": seq, "first_seq": self.frames[0][0], "env_id": f.env_id,
                         "step": f.step, "reward": f.reward, "done": f.done}  # fmt: skip
            return {
                "run_id": self.run_id,
                "world": {"name": spec.name, "subtasks": [s.name for s in spec.subtasks],
                          "targets": [t.name for t in spec.targets], "options": names,
                          "n_agents": spec.n_agents},
                "kl_target": self.kl_target,
                "updates": series,
                "n_updates": len(self.updates),
                "weights": {"update": [w["update"] for w in weights],
                            "targets": weights[-1]["targets"] if weights else [],
                            "values": [w["weights"] for w in weights],
                            "lambda": [w["lambda"] for w in weights]},
                "options": options,
                "decisions": {"total": self.decisions_total,
                              "entries": list(reversed(self.decisions))[:50]},
                "episodes": dict(self.episodes),
                "frame": frame,
                "services": services,
                "messages": dict(self.messages),
                "errors": self.errors,
            }  # fmt: skip

    def frame_png(self, seq: int | None = None) -> bytes | None:
        """Env 0's frame ``seq`` (the newest when None or no longer kept) as a PNG; None when
        no frame has arrived."""
        from PIL import Image

        from dagcraft.services.monitor.replay import frame_state

        with self._lock:
            if not self.frames:
                return None
            kept = {s: f for s, f in self.frames}
            frame = kept.get(seq, self.frames[-1][1]) if seq is not None else self.frames[-1][1]
            spec = self.spec
        with self._render_lock:  # pygame surfaces are not for concurrent use
            if self._renderer is None or self._renderer.spec is not spec:
                from dagcraft.render import Renderer

                self._renderer = Renderer(spec, cell=8)
            state = frame_state(spec, frame)
            if state is None:
                return None
            image = self._renderer.draw(state, 0)
        buf = io.BytesIO()
        Image.fromarray(image).save(buf, format="PNG")
        return buf.getvalue()


def create_app(state: DashboardState) -> FastAPI:
    """The dashboard's HTTP API and page (GET only)."""
    app = FastAPI(title="dagcraft dashboard", docs_url=None, redoc_url=None, openapi_url=None)

    @app.get("/api/state")
    def api_state() -> JSONResponse:
        return JSONResponse(state.snapshot(), headers={"Cache-Control": "no-store"})

    @app.get("/api/frame.png")
    def api_frame(seq: int | None = Query(default=None)) -> Response:
        png = state.frame_png(seq)
        if png is None:
            return Response(status_code=404, content=b"no frame yet")
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    @app.get("/")
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app


class DashboardServer:
    """uvicorn serving :func:`create_app` in a daemon thread. The socket is bound here, so a
    busy port fails at once (``OSError``) and port 0 gives a free port (:attr:`port`)."""

    def __init__(self, state: DashboardState, host: str = "127.0.0.1", port: int = DEFAULT_PORT):
        self.state, self.host = state, host
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((host, port))
            self._sock.listen(64)
        except OSError:
            self._sock.close()
            raise
        self.port = int(self._sock.getsockname()[1])
        config = uvicorn.Config(create_app(state), log_level="warning", lifespan="off")
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._sock]},
                                        name="dashboard", daemon=True)  # fmt: skip

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def start(self, timeout_s: float = 10.0) -> DashboardServer:
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started and self._thread.is_alive():
            if time.monotonic() > deadline:
                raise RuntimeError(f"the dashboard did not start within {timeout_s}s")
            time.sleep(0.02)
        log.info("dashboard on %s", self.url)
        return self

    def close(self) -> None:
        self._server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self._sock.close()


def feed_recording(state: DashboardState, path: str | Path, *, speed: float = 0.0,
                   stop: threading.Event | None = None) -> int:  # fmt: skip
    """Ingest every message of the recording at ``path`` into ``state``, at the recorded pace
    divided by ``speed`` (0: all at once); returns the number of messages fed."""
    from dagcraft.services.monitor.recorder import read_messages

    n, first_ns, t0 = 0, None, time.monotonic()
    for rec in read_messages(path):
        if stop is not None and stop.is_set():
            break
        if speed > 0:
            first_ns = rec.log_time_ns if first_ns is None else first_ns
            wait = t0 + (rec.log_time_ns - first_ns) / 1e9 / speed - time.monotonic()
            if wait > 0 and stop is not None and stop.wait(wait):
                break
            if wait > 0 and stop is None:
                time.sleep(wait)
        state.ingest(rec.key, rec.message_type, rec.payload, rec.publish_time_ns)
        n += 1
    return n


def serve_recording(path: str | Path, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                    speed: float = 0.0, stop: threading.Event | None = None) -> int:  # fmt: skip
    """``dagcraft dashboard FILE.mcap|RUN_DIR``: the dashboard of a recording (one file, or
    every segment of a run folder in order), until ``stop`` or Ctrl-C."""
    from dagcraft.services.monitor.recorder import recording_files
    from dagcraft.services.monitor.replay import _world_of

    path = Path(path)
    files = recording_files(path)
    if not files:
        raise FileNotFoundError(f"no recording at {path}")
    stop = stop or threading.Event()
    run_id = path.name if path.is_dir() else path.parent.name
    state = DashboardState(_world_of(path), run_id=run_id)
    server = DashboardServer(state, host, port).start()

    def feed() -> None:
        for file in files:
            if stop.is_set():
                break
            feed_recording(state, file, speed=speed, stop=stop)

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    log.info("dashboard of %s on %s (Ctrl-C to stop)", path, server.url)
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        server.close()
        feeder.join(timeout=2.0)
    return 0
