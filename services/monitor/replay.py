"""Replay of a recording: re-publish an MCAP file onto the bus, or render its frames to a GIF.

:func:`replay` reads a recording made by the monitor (:mod:`.recorder`; an indexed file: run
``dagcraft mcap recover`` on a crashed one first) in log-time order and re-publishes every
message with :meth:`dagcraft.bus.Bus.publish_raw`: the payload is the recorded bytes, untouched,
and the encoding names the recorded message type, so a subscriber sees what the live run's
subscribers saw (and rejects what they rejected). The gaps between messages are the recorded
gaps (log times) divided by ``speed``; ``speed=0`` or ``inf`` publishes as fast as the bus
takes it.

``run_id`` rewrites the run chunk of every key (``dagcraft/<run>/...`` becomes
``dagcraft/<run_id>/...``), so a replay can go onto a router where a live run is going on
without the live services hearing it (a recording holds the learner's final STOP on
``dagcraft/<run>/control``, and heartbeats a launcher would take for live services). Only keys
are rewritten: the ``Header.run_id`` inside the payloads keeps the recorded value.

:func:`render_frames` draws the recorded ``dagcraft.v1.Frame`` messages of one env (what the sim
publishes for the first env of its shard) with :class:`dagcraft.render.Renderer`,
on a 1-env :class:`~dagcraft.services.sim.core.CraftSim` of the recording's world (its
``dagcraft.v1.WorldSpec`` message; the default world when there is none) whose state is set
from each frame, and writes them as an animated GIF.

:func:`run_replay` is the ``dagcraft replay`` command: it connects to a router (or starts an
embedded one), replays, and returns the counts.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dagcraft import topics as topics_mod
from dagcraft.bus import Bus
from dagcraft.proto import pb
from dagcraft.render import FrameState
from dagcraft.services.monitor.recorder import read_messages, recording_files

__all__ = ["render_frames", "replay", "rewrite_run", "run_replay", "topic_filter"]

log = logging.getLogger("dagcraft.replay")

FRAME_TYPE = topics_mod.FRAME.message
WORLD_TYPE = topics_mod.WORLD.message
_MAX_SLEEP_S = 0.25  # a long gap is slept in slices, so ``stop`` is noticed promptly

Stop = threading.Event | Callable[[], bool] | None


def _wildcard(topic: topics_mod.Topic) -> str:
    """The key expression of a topic kind for every run, worker and service."""
    return topic.pattern.replace("{run}", "*").replace("{worker}", "*").replace("{service}", "*")


def topic_filter(selection: list[str] | str | None) -> list[str] | None:
    """Key expressions for a topic selection: each entry is a topic name of
    :data:`dagcraft.topics.TOPICS` (``"rollout"``, ``"frame"`` ...: every key of that kind, any
    run) or a key / Zenoh-style key expression (``dagcraft/run1/sim/*/rollout``). ``None``: all."""
    if selection is None:
        return None
    if isinstance(selection, str):
        selection = [selection]
    by_name = {t.name: t for t in topics_mod.TOPICS}
    return [_wildcard(by_name[s]) if s in by_name else s for s in selection]


def rewrite_run(key: str, run_id: str | None) -> str:
    """``key`` with its run chunk replaced by ``run_id`` (keys outside ``dagcraft/<run>/...``
    and ``run_id=None`` are returned unchanged)."""
    if run_id is None:
        return key
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != topics_mod.ROOT:
        return key
    parts[1] = run_id
    return "/".join(parts)


def _stopped(stop: Stop) -> bool:
    if stop is None:
        return False
    if isinstance(stop, threading.Event):
        return stop.is_set()
    return bool(stop())


def _sleep(seconds: float, stop: Stop) -> bool:
    """Sleep ``seconds`` unless stopped first; returns whether it was stopped."""
    deadline = time.monotonic() + seconds
    while True:
        if _stopped(stop):
            return True
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        if isinstance(stop, threading.Event):
            if stop.wait(min(left, _MAX_SLEEP_S)):
                return True
        else:
            time.sleep(min(left, _MAX_SLEEP_S))


def replay(
    path: str | os.PathLike[str],
    bus: Bus,
    *,
    speed: float = 1.0,
    topics: list[str] | None = None,
    run_id: str | None = None,
    stop: Stop = None,
) -> dict[str, Any]:
    """Re-publish the recording at ``path`` onto ``bus``; returns the counts.

    :param speed: time scale of the recorded gaps (2.0: twice as fast); ``0`` or ``inf``: no
        waiting at all.
    :param topics: topic names and/or key expressions to replay (see :func:`topic_filter`),
        matched against the *recorded* keys; ``None`` replays everything.
    :param run_id: the run id the keys are rewritten to (see :func:`rewrite_run`).
    :param stop: a ``threading.Event`` (or a callable returning True) that ends the replay
        early (``stopped`` is then True in the result).

    Returns ``{"messages", "bytes", "errors", "stopped", "span_s", "wall_s", "keys"}``:
    messages / bytes published, messages the bus refused to publish (e.g. over its payload
    limit; logged), whether ``stop`` ended it, the recorded log-time span of what was published,
    the wall time taken, and ``{published key: messages}``.

    Raises ``ValueError`` for a negative or NaN speed, an invalid run id, or a file without a
    valid summary (a crashed recorder's: run :func:`~.recorder.recover` first).
    """
    speed = float(speed)
    if math.isnan(speed) or speed < 0:
        raise ValueError(f"speed must be >= 0 (0 or inf: as fast as possible), got {speed}")
    if run_id is not None:
        topics_mod.everything(run_id)  # validates the chunk (ValueError)
    scale = 0.0 if speed == 0 or math.isinf(speed) else 1.0 / speed
    exprs = topic_filter(topics)

    keys: dict[str, int] = {}
    n = size = errors = 0
    stopped = False
    first_ns = last_ns = None
    wall0 = time.monotonic()
    for rec in read_messages(path, topics=exprs):
        if first_ns is None:
            first_ns = rec.log_time_ns
        if scale:
            due = wall0 + (rec.log_time_ns - first_ns) / 1e9 * scale
            wait = due - time.monotonic()
            if wait > 0 and _sleep(wait, stop):
                stopped = True
                break
        if _stopped(stop):
            stopped = True
            break
        key = rewrite_run(rec.key, run_id)
        try:
            size += bus.publish_raw(key, rec.payload, rec.message_type)
        except ValueError as exc:  # oversized for this bus, an empty type, a bad key
            errors += 1
            log.warning("not replayed (%s): %s", rec.key, exc)
            continue
        n += 1
        keys[key] = keys.get(key, 0) + 1
        last_ns = rec.log_time_ns
    span = (last_ns - first_ns) / 1e9 if first_ns is not None and last_ns is not None else 0.0
    return {
        "messages": n,
        "bytes": size,
        "errors": errors,
        "stopped": stopped,
        "span_s": span,
        "wall_s": time.monotonic() - wall0,
        "keys": dict(sorted(keys.items())),
    }


def _world_of(path: str | os.PathLike[str]):
    """The world of a recording (a file or a run folder): its first WorldSpec message; for a
    later segment of a run (the world is published once, at the start) the first one among its
    run folder's segments; else the default world."""
    from dagcraft.world import load_world, parse_world_text

    path = Path(path)
    files = recording_files(path)
    if path.is_file():  # a segment: then the others of its run, in order
        files += [p for p in recording_files(path.parent) if p != path]
    expr = _wildcard(topics_mod.WORLD)
    for file in files:
        try:
            records = list(read_messages(file, topics=[expr]))
        except ValueError:  # a sibling segment that is not indexed (its monitor was killed)
            continue
        for rec in records:
            if rec.message_type != WORLD_TYPE:
                continue
            try:
                msg = pb.WorldSpec.FromString(rec.payload)
                if msg.source_yaml:
                    return parse_world_text(msg.source_yaml, f"{file}:{rec.key}")
            except Exception as exc:  # a garbled world message: fall back to the default world
                log.warning("unusable world spec in %s (%s); using the default world", file, exc)
            return load_world(None)
    return load_world(None)


def frame_state(spec, frame: pb.Frame) -> FrameState | None:
    """The env state a recorded Frame shows (for the renderer); None when it does not fit the
    world."""
    a = spec.n_agents
    if not (len(frame.agent_x) == len(frame.agent_y) == len(frame.agent_hp) == a):
        return None
    x = np.asarray(frame.agent_x, np.intp)
    y = np.asarray(frame.agent_y, np.intp)
    if (x < 0).any() or (x >= spec.width).any() or (y < 0).any() or (y >= spec.height).any():
        return None
    st = FrameState(spec)
    st.x[0] = x
    st.y[0] = y
    st.hp[0] = np.asarray(frame.agent_hp, np.float32)
    if frame.enemy_x and frame.enemy_y and spec.enemy is not None:
        ex, ey = int(frame.enemy_x[0]), int(frame.enemy_y[0])
        if 0 <= ex < spec.width and 0 <= ey < spec.height:
            st.ex[0], st.ey[0] = ex, ey
        hp = int(frame.enemy_hp[0]) if frame.enemy_hp else 0
        alive = bool(frame.enemy_alive[0]) if frame.enemy_alive else hp > 0
        st.ehp[0] = hp if alive else 0
    n_items = len(spec.items)
    st.bits[0] = sum(1 << i for i, c in enumerate(frame.inventory[:n_items]) if c > 0)
    st.t[0] = int(frame.step)
    initial = spec.initial_option_indices
    opts = list(frame.options[:a]) + [-1] * (a - len(frame.options))
    st.options[0] = [o if 0 <= o < len(spec.options) else initial[i] for i, o in enumerate(opts)]
    return st


def render_frames(
    path: str | os.PathLike[str],
    out_gif: str | os.PathLike[str],
    *,
    env_id: int | None = None,
    max_frames: int = 2000,
    fps: int = 15,
    cell: int = 8,
) -> dict[str, Any]:
    """Draw the recorded ``dagcraft.v1.Frame`` messages of ``env_id`` into the GIF ``out_gif``.

    ``env_id=None``: the env of the first Frame of the recording (frames of other envs, from
    other sim workers, are left out). At most ``max_frames`` frames are drawn, in log-time order.
    Frames that do not parse or do not fit the world are skipped (counted). Pillow merges
    consecutive identical frames (an env paused while it awaits the commander), so the GIF may
    hold fewer frames than ``frames`` says (their durations add up).

    Returns ``{"path", "frames", "skipped", "env_id", "world"}``; raises ``ValueError`` when the
    recording holds no usable frame of that env.
    """
    from dagcraft import render

    if max_frames < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    spec = _world_of(path)
    renderer = render.Renderer(spec, cell=cell)
    images: list[np.ndarray] = []
    skipped = 0
    for rec in read_messages(path, topics=[_wildcard(topics_mod.FRAME)]):
        if rec.message_type != FRAME_TYPE:
            skipped += 1
            continue
        try:
            frame = pb.Frame.FromString(rec.payload)
        except Exception:
            skipped += 1
            continue
        if env_id is None:
            env_id = int(frame.env_id)
        if frame.env_id != env_id:
            continue
        state = frame_state(spec, frame)
        if state is None:
            skipped += 1
            continue
        images.append(renderer.draw(state, 0))
        if len(images) >= max_frames:
            break
    if not images:
        which = "any env" if env_id is None else f"env {env_id}"
        raise ValueError(f"{path}: no usable {FRAME_TYPE} message of {which}")
    out = render.write_gif(images, Path(out_gif), fps=fps)
    return {
        "path": str(out),
        "frames": len(images),
        "skipped": skipped,
        "env_id": env_id,
        "world": spec.name,
    }


def run_replay(
    path: str | os.PathLike[str],
    *,
    connect: str | None = None,
    speed: float = 1.0,
    topics: list[str] | None = None,
    run_id: str | None = None,
    stop: Stop = None,
) -> dict[str, Any]:
    """``dagcraft replay``: replay ``path`` onto the router at ``connect``, or onto an embedded
    router on a free loopback port when ``connect`` is None (then nobody else listens: a hint
    is logged). Returns :func:`replay`'s counts plus ``"endpoint"``."""
    from contextlib import ExitStack

    from dagcraft.bus import Router

    if not Path(path).is_file():
        raise FileNotFoundError(f"no recording at {path}")
    with ExitStack() as stack:
        if connect is None:
            router = stack.enter_context(Router())
            endpoint = router.endpoint
            log.warning(
                "replaying onto an embedded Zenoh router on %s: nothing else is connected to it, "
                "so nobody hears the replay; pass --connect tcp/HOST:PORT to replay onto a "
                "running router (and --run-id NEW to keep clear of a live run)",
                endpoint,
            )
        else:
            endpoint = connect
        bus = stack.enter_context(Bus.connect(endpoint, mode="client", name="replay"))
        counts = replay(path, bus, speed=speed, topics=topics, run_id=run_id, stop=stop)
    return counts | {"endpoint": endpoint}
