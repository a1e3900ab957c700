"""Every message of dagcraft: conversions between the data that crosses roles
(``dagcraft.contracts``, the rollout, the stats dict, the world spec) and the ``dagcraft.v1``
protobuf messages. The Zenoh transport encodes and decodes through :func:`encode` /
:func:`decode` (one entry per topic); the local transport records through the same encoders;
the cores never import protobuf.

Every ``*_from_msg`` validates what it reads (names, dtypes, shapes, ranges) and raises
``ValueError`` with what was wrong, so a service can reject a bad message and keep running.

Every ``str`` that goes into a ``string`` field goes through :func:`dagcraft.text.clean_text`
(``_t``): text is made valid UTF-8 where it enters (replies, files, Control), and here once
more, so no message is lost to a ``UnicodeEncodeError`` whatever a caller hands in.
"""

from __future__ import annotations

import os
import time
from itertools import count

import numpy as np
import torch

from dagcraft import topics
from dagcraft.contracts import (
    Answer,
    Episodes,
    Frames,
    PolicyUpdate,
    QueryRecord,
    Report,
    Requests,
    Stop,
    WeightUpdate,
)
from dagcraft.layout import state_from_raw
from dagcraft.proto import pack_array, pb, unpack_array
from dagcraft.rollout import Rollout
from dagcraft.text import clean_text as _t
from dagcraft.text import lossless_bytes
from dagcraft.world import WorldSpec

_SEQ = count(1)


def header(run_id: str, sender: str) -> pb.Header:
    return pb.Header(run_id=_t(run_id), sender=_t(sender), seq=next(_SEQ), stamp_ns=time.time_ns())


# ---- rollouts ---------------------------------------------------------------------------------
_RAW = ("x", "y", "hp", "ex", "ey", "ehp", "bits", "t")
_PER_AGENT = {"options": "int8", "actions": "int8", "logp": "float32", "rewards": "float32"}
_PER_ENV = {"env_rewards": "float32", "dones": "bool", "masks": "bool"}
_EPISODES = {
    "final_bits": "int64",
    "final_return": "float32",
    "final_length": "int32",
    "game_over": "bool",
}


def rollout_to_msg(ro: Rollout, run_id: str, sender: str) -> pb.RolloutBatch:
    """Compact: the raw integer state (the learner rebuilds the float state and observations),
    per-agent options/actions/log-probs/rewards, per-env rewards/dones/masks, finished episodes."""
    msg = pb.RolloutBatch(
        header=header(run_id, sender),
        worker=ro.worker,
        policy_version=ro.policy_version,
        num_envs=ro.num_envs,
        num_steps=ro.num_steps,
        env_offset=ro.env_offset,
        commander_queries=ro.commander_queries,
        staleness_resets=ro.staleness_resets,
        collect_seconds=ro.collect_s,
    )
    msg.arrays.append(pack_array("first_gain", ro.first_gain.astype(np.int32, copy=False)))
    for k in _RAW:
        msg.arrays.append(pack_array(f"raw.{k}", ro.raw[k]))
    for k, dtype in (_PER_AGENT | _PER_ENV).items():
        msg.arrays.append(pack_array(k, getattr(ro, k).astype(dtype, copy=False)))
    for k, dtype in _EPISODES.items():
        msg.arrays.append(pack_array(f"ep.{k}", ro.episodes[k].astype(dtype, copy=False)))
    return msg


def rollout_from_msg(msg: pb.RolloutBatch, spec: WorldSpec) -> Rollout:
    arrays = {}
    for a in msg.arrays:
        if a.name in arrays:
            raise ValueError(f"rollout: duplicate array {a.name!r}")
        arrays[a.name] = unpack_array(a)
    t_len, n, agents = int(msg.num_steps), int(msg.num_envs), spec.n_agents
    if t_len < 1 or n < 1:
        raise ValueError(f"rollout: num_steps {t_len} and num_envs {n} must be >= 1")

    def get(name: str, shape: tuple, dtype: str | None = None) -> np.ndarray:
        if name not in arrays:
            raise ValueError(f"rollout: missing array {name!r}")
        a = arrays[name]
        if a.shape != shape:
            raise ValueError(f"rollout: {name} has shape {a.shape}, expected {shape}")
        if dtype is not None and a.dtype != np.dtype(dtype):
            raise ValueError(f"rollout: {name} has dtype {a.dtype}, expected {dtype}")
        return a

    raw = {}
    for k in _RAW:
        shape = (t_len + 1, n, agents) if k in ("x", "y", "hp") else (t_len + 1, n)
        raw[k] = get(f"raw.{k}", shape)
        # integers (agent HP may be fractional); NaN or inf would become a non-finite state
        kinds = "iuf" if k == "hp" else "iu"
        if raw[k].dtype.kind not in kinds or not np.isfinite(raw[k]).all():
            raise ValueError(f"rollout: raw.{k} has dtype {raw[k].dtype} or non-finite values")
    enemy_hp = spec.enemy.hp if spec.enemy is not None else 0
    for k, hi in (("hp", spec.agent_hp), ("ehp", enemy_hp), ("t", spec.episode_length)):
        if (raw[k] < 0).any() or (raw[k] > hi).any():
            raise ValueError(f"rollout: raw.{k} is outside [0, {hi}]")
    if (raw["bits"].astype(np.int64) >= 1 << len(spec.items)).any() or (raw["bits"] < 0).any():
        raise ValueError("rollout: raw.bits names items the world does not have")
    for k in ("x", "ex"):
        if (raw[k] < 0).any() or (raw[k] >= spec.width).any():
            raise ValueError(f"rollout: raw.{k} is off the grid")
    for k in ("y", "ey"):
        if (raw[k] < 0).any() or (raw[k] >= spec.height).any():
            raise ValueError(f"rollout: raw.{k} is off the grid")
    options = get("options", (t_len + 1, n, agents), "int8")
    if (options < 0).any() or (options >= len(spec.options)).any():
        raise ValueError("rollout: options out of range")
    actions = get("actions", (t_len, n, agents), "int8")
    if (actions < 0).any() or (actions >= 5).any():
        raise ValueError("rollout: actions out of range")
    per_agent = {
        k: get(k, (t_len, n, agents), d)
        for k, d in _PER_AGENT.items()
        if k not in ("options", "actions")
    }
    per_env = {k: get(k, (t_len, n), d) for k, d in _PER_ENV.items()}
    for k, v in {**per_agent, **per_env}.items():
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            raise ValueError(f"rollout: {k} has non-finite values")
    bits = arrays.get("ep.final_bits")
    if bits is None or bits.ndim != 1:
        raise ValueError("rollout: ep.final_bits must be a 1-d array")
    episodes = {k: get(f"ep.{k}", (bits.shape[0],), d) for k, d in _EPISODES.items()}
    first_gain = get("first_gain", (len(spec.items),), "int32")
    if (first_gain < -1).any() or (first_gain >= t_len).any():
        raise ValueError(f"rollout: first_gain outside [-1, {t_len})")
    return Rollout(
        state=state_from_raw(spec, raw),
        options=options,
        actions=actions,
        policy_version=int(msg.policy_version),
        worker=int(msg.worker),
        episodes=episodes,
        raw=raw,
        env_offset=int(msg.env_offset),
        first_gain=first_gain,
        commander_queries=int(msg.commander_queries),
        staleness_resets=int(msg.staleness_resets),
        collect_s=float(msg.collect_seconds) if np.isfinite(msg.collect_seconds) else 0.0,
        **per_agent,
        **per_env,
    )


# ---- policy weights ---------------------------------------------------------------------------
def policy_to_msg(update: PolicyUpdate, run_id: str, sender: str) -> pb.PolicyWeights:
    msg = pb.PolicyWeights(
        header=header(run_id, sender), version=update.version, incarnation=update.incarnation,
        format="torch-state-dict/float32", waiting_for=list(update.waiting_for),
    )  # fmt: skip
    for name, tensor in update.state_dict.items():
        msg.tensors.append(pack_array(name, tensor.detach().cpu().numpy()))
    return msg


def policy_from_msg(msg: pb.PolicyWeights) -> PolicyUpdate:
    """The tensors of a PolicyWeights message (finite float32); the receiver checks names and
    shapes against its own actor (``nets.check_state_dict``)."""
    out = {}
    for t in msg.tensors:
        if t.name in out:
            raise ValueError(f"policy: duplicate tensor {t.name!r}")
        a = unpack_array(t)
        if a.dtype.kind != "f":
            raise ValueError(f"policy: {t.name} is not floating point")
        with np.errstate(over="ignore"):
            a = a.astype(np.float32, copy=False)
        if not np.isfinite(a).all():
            raise ValueError(f"policy: {t.name} has non-finite float32 values")
        out[t.name] = torch.from_numpy(a)
    return PolicyUpdate(int(msg.version), out, int(msg.incarnation),
                        tuple(int(w) for w in msg.waiting_for))  # fmt: skip


# ---- commander traffic ------------------------------------------------------------------------
def requests_to_msg(
    report: Report, spec: WorldSpec, *, run_id: str, sender: str
) -> pb.InventoryReport:
    req = report.requests
    inv = ((req.bits[:, None] >> np.arange(len(spec.items))) & 1).astype(np.uint32)
    return pb.InventoryReport(
        header=header(run_id, sender),
        env_step=report.env_step,
        policy_version=report.policy_version,
        worker=report.worker,
        n_agents=spec.n_agents,
        n_items=len(spec.items),
        env_ids=req.env_ids.tolist(),
        request_ids=req.request_ids.tolist(),
        inventory=inv.reshape(-1).tolist(),
        options=req.options.reshape(-1).tolist(),
        option_age=req.ages.reshape(-1).tolist(),
        triggers=req.triggers.reshape(-1).tolist(),
    )


#: Largest ``Trigger`` value (proto3 enums are open: a sender may put any number there).
_MAX_TRIGGER = max(pb.Trigger.values())


def report_from_msg(msg: pb.InventoryReport, spec: WorldSpec) -> Report:
    k, a, n_items = len(msg.env_ids), spec.n_agents, len(spec.items)
    if msg.n_agents != a or msg.n_items != n_items:
        raise ValueError(
            f"report: {msg.n_agents} agents x {msg.n_items} items, the world has {a} x {n_items}"
        )
    for name, length in (("request_ids", k), ("inventory", k * n_items), ("options", k * a),
                         ("option_age", k * a), ("triggers", k * a)):  # fmt: skip
        if len(getattr(msg, name)) != length:
            raise ValueError(
                f"report: {name} has {len(getattr(msg, name))} values, expected {length}"
            )
    inv = np.array(msg.inventory, np.int64).reshape(k, n_items)
    if (inv > 1).any():
        raise ValueError("report: inventory counts above 1 (items are 0/1)")
    options = np.array(msg.options, np.int64).reshape(k, a)
    if (options < 0).any() or (options >= len(spec.options)).any():
        raise ValueError("report: option out of range")
    triggers = np.array(msg.triggers, np.int64).reshape(k, a)
    if (triggers < 0).any() or (triggers > _MAX_TRIGGER).any():
        raise ValueError(f"report: trigger out of range [0, {_MAX_TRIGGER}]")
    requests = Requests(
        env_ids=np.array(msg.env_ids, np.int64),
        request_ids=np.array(msg.request_ids, np.uint64),
        bits=(inv << np.arange(n_items)).sum(axis=1),
        options=options,
        ages=np.array(msg.option_age, np.int64).reshape(k, a),
        triggers=triggers,
    )
    return Report(int(msg.worker), requests, int(msg.env_step), int(msg.policy_version))


def assignment_to_msg(
    answer: Answer, spec: WorldSpec, *, run_id: str, sender: str
) -> pb.OptionAssignment:
    return pb.OptionAssignment(
        header=header(run_id, sender),
        request_ids=[int(r) for r in answer.request_ids],
        env_ids=[int(e) for e in answer.env_ids],
        n_agents=spec.n_agents,
        options=np.asarray(answer.options).reshape(-1).tolist(),
        sources=[int(s) for s in answer.sources],
        reasoning=_t(answer.reasoning),
        latency_s=answer.latency_s,
    )


def assignment_from_msg(msg: pb.OptionAssignment, spec: WorldSpec) -> Answer:
    k, a = len(msg.env_ids), spec.n_agents
    if len(msg.request_ids) != k or len(msg.options) != k * a or msg.n_agents != a:
        raise ValueError("assignment: request_ids/env_ids/options lengths disagree")
    if len(msg.sources) not in (0, k):
        raise ValueError("assignment: sources has the wrong length")
    options = np.array(msg.options, np.int64).reshape(k, a)
    if (options < -1).any() or (options >= len(spec.options)).any():
        raise ValueError("assignment: option out of range")
    sources = np.array(msg.sources, np.int8) if msg.sources else np.zeros(k, np.int8)
    return Answer(np.array(msg.env_ids, np.int64), np.array(msg.request_ids, np.uint64), options,
                  sources, latency_s=float(msg.latency_s), reasoning=msg.reasoning)  # fmt: skip


# ---- stats --------------------------------------------------------------------------------------
def stats_to_msg(s: dict, spec: WorldSpec, *, run_id: str, sender: str) -> pb.TrainingStats:
    names = list(s["completion"])
    return pb.TrainingStats(
        header=header(run_id, sender),
        update=s["update"],
        env_steps=s["env_steps"],
        policy_version=s["policy_version"],
        subtasks=[_t(n) for n in names],
        completion_rates=[s["completion"][n] for n in names],
        goal_success_rate=s["goal_success_rate"],
        td_error_mean=s["td_error_mean"],
        td_error_var=s["td_error_var"],
        approx_kl_max=s["approx_kl_max"],
        approx_kl_mean=s["approx_kl_mean"],
        early_stop=s["early_stop"],
        kl_early_stops_total=s["kl_early_stops_total"],
        policy_loss=s["policy_loss"],
        value_loss=s["value_loss"],
        entropy=s["entropy"],
        explained_variance=s["explained_variance"] if np.isfinite(s["explained_variance"]) else 0.0,
        clipfrac=s["clipfrac"],
        env_steps_per_s=s["env_steps_per_s"],
        update_seconds=s["update_seconds"],
        wall_s=s["wall_s"],
        episodes=s["episodes"],
        mean_episode_return=s["mean_episode_return"],
        policy_lag=float(s.get("policy_lag", 0)),
        mean_env_reward=float(s.get("mean_env_reward", 0.0)),
        commander_queries=int(s.get("llm_queries", 0)),
        staleness_resets=int(s.get("staleness_resets", 0)),
        rollout_seconds=float(s.get("rollout_seconds", 0.0)),
    )


def stats_from_msg(msg: pb.TrainingStats, spec: WorldSpec) -> dict:
    """What a TrainingStats message tells a role (the Mixing Board reads update, completion,
    TD errors and the mean env reward), as the learner's stats dict has it."""
    completion = dict(zip(msg.subtasks, msg.completion_rates, strict=False))
    if len(msg.subtasks) != len(msg.completion_rates) or set(completion) != {
        s.name for s in spec.subtasks
    }:
        raise ValueError(f"stats: subtasks {sorted(completion)} are not the world's")
    values = [*msg.completion_rates, *msg.td_error_mean, *msg.td_error_var, msg.mean_env_reward]
    if not np.isfinite(values).all():
        raise ValueError("stats: non-finite completion, TD error or reward")
    return {
        "update": int(msg.update), "env_steps": int(msg.env_steps),
        "policy_version": int(msg.policy_version), "completion": completion,
        "goal_success_rate": float(msg.goal_success_rate),
        "td_error_mean": [float(x) for x in msg.td_error_mean],
        "td_error_var": [float(x) for x in msg.td_error_var],
        "mean_env_reward": float(msg.mean_env_reward),
        "mean_episode_return": float(msg.mean_episode_return),
    }  # fmt: skip


def episodes_to_msgs(batch: Episodes, spec: WorldSpec) -> list[pb.EpisodeSummary]:
    """One EpisodeSummary per episode that ended during a rollout."""
    ep, goal = batch.episodes, spec.bits(spec.goal_subtasks)
    out = []
    for i in range(len(ep["final_bits"])):
        bits = int(ep["final_bits"][i])
        reached = [
            s
            for s in spec.topo_order
            if bits >> spec.item_index[spec.subtask_by_name[s].produces] & 1
        ]
        won = goal != 0 and (bits & goal) == goal
        over = bool(ep["game_over"][i])
        out.append(pb.EpisodeSummary(
            worker=batch.worker, env_id=int(ep["env_id"][i]) + batch.env_offset,
            episode_return=float(ep["final_return"][i]), length=int(ep["final_length"][i]),
            subtasks_reached=[_t(n) for n in reached], terminated=won or over,
            truncated=not (won or over), game_over=over, goal=int(won),
        ))  # fmt: skip
    return out


def frames_to_msgs(f: Frames, spec: WorldSpec) -> list[pb.Frame]:
    """Env 0 of the shard, every step of the rollout, from the rollout's raw state."""
    raw = f.raw
    crossing = 1 << spec.item_index[spec.crossing_item] if spec.crossing_item else 0
    out = []
    for t in range(f.dones.shape[0]):
        bits = int(raw["bits"][t, 0])
        out.append(pb.Frame(
            env_id=f.env_offset, step=int(raw["t"][t, 0]),
            agent_x=raw["x"][t, 0].tolist(), agent_y=raw["y"][t, 0].tolist(),
            agent_hp=[int(h) for h in raw["hp"][t, 0]],
            enemy_x=[int(raw["ex"][t, 0])], enemy_y=[int(raw["ey"][t, 0])],
            enemy_hp=[int(raw["ehp"][t, 0])], enemy_alive=[bool(raw["ehp"][t, 0] > 0)],
            inventory=[bits >> i & 1 for i in range(len(spec.items))],
            options=f.options[t, 0].tolist(), reward=float(f.env_rewards[t, 0]),
            done=bool(f.dones[t, 0]), crossing_open=bool(bits & crossing) if crossing else True,
        ))  # fmt: skip
    return out


# ---- the world, the Mixing Board's weights, the query log, control ------------------------------
def world_to_msg(spec: WorldSpec) -> pb.WorldSpec:
    return pb.WorldSpec(
        name=_t(spec.name), source_yaml=_t(spec.source_yaml), sha256=spec.sha256,
        width=spec.width, height=spec.height, n_agents=spec.n_agents,
        items=[_t(n) for n in spec.items], options=[_t(o.name) for o in spec.options],
        episode_length=spec.episode_length,
    )  # fmt: skip


def weights_to_msg(w: WeightUpdate, *, run_id: str, sender: str) -> pb.WeightVector:
    return pb.WeightVector(
        header=header(run_id, sender), intervention_id=w.intervention_id, update=w.update,
        subtasks=[_t(n) for n in w.subtasks], raw_logits=list(w.raw_logits),
        softmax_weights=list(w.softmax_weights), ema_weights=list(w.ema_weights),
        reasoning=_t(w.reasoning), trigger=_t(w.trigger), rolled_back=w.rolled_back,
        budget_k=round(w.budget_k), shaping_lambda=float(w.shaping_lambda),
    )  # fmt: skip


def weights_from_msg(msg: pb.WeightVector, spec: WorldSpec) -> WeightUpdate:
    n = len(spec.targets)
    w = list(msg.ema_weights)
    if len(w) != n or not all(np.isfinite(w)) or min(w) < 0:
        raise ValueError(f"weights: {len(w)} weights (want {n} finite, >= 0)")
    if not 0.0 <= msg.shaping_lambda <= 1.0:
        raise ValueError(f"weights: lambda {msg.shaping_lambda} outside [0, 1]")
    return WeightUpdate(
        update=int(msg.update), subtasks=list(msg.subtasks), ema_weights=w,
        shaping_lambda=float(msg.shaping_lambda), budget_k=float(msg.budget_k),
        intervention_id=int(msg.intervention_id), raw_logits=list(msg.raw_logits),
        softmax_weights=list(msg.softmax_weights), reasoning=msg.reasoning, trigger=msg.trigger,
        rolled_back=msg.rolled_back,
    )  # fmt: skip


_KINDS = {
    "assignment": pb.CommanderQueryLog.KIND_ASSIGNMENT,
    "repair": pb.CommanderQueryLog.KIND_REPAIR,
    "weights": pb.CommanderQueryLog.KIND_WEIGHTS,
}


def query_log_to_msg(
    rec: QueryRecord, *, run_id: str = "", sender: str = ""
) -> pb.CommanderQueryLog:
    """A query record as the CommanderQueryLog message that the recording keeps: text made
    valid UTF-8; a raw reply that needed it is also kept losslessly in ``raw_reply_bytes``
    (the record's own bytes, or, for a record built with a raw reply that was never cleaned,
    its ``lossless_bytes``)."""
    raw = _t(rec.raw_reply)
    raw_bytes = rec.raw_reply_bytes or (
        b"" if raw == rec.raw_reply else lossless_bytes(rec.raw_reply)
    )
    return pb.CommanderQueryLog(
        header=header(run_id, sender), request_id=rec.request_id, kind=_KINDS.get(rec.kind, 0),
        backend=_t(rec.backend), model=_t(rec.model), prompt=_t(rec.prompt), raw_reply=raw,
        parsed_json=_t(rec.parsed_json), latency_s=rec.latency_s, cache_hit=rec.cache_hit,
        error=_t(rec.error), attempt=rec.attempt, fallback=rec.fallback, repaired=rec.repaired,
        reasoning=_t(rec.reasoning), n_envs_served=rec.n_envs_served, n_states=rec.n_states,
        raw_reply_bytes=raw_bytes,
    )  # fmt: skip


_KIND_NAMES = {v: k for k, v in _KINDS.items()}


def query_log_from_msg(msg: pb.CommanderQueryLog) -> QueryRecord:
    """The query record of a CommanderQueryLog (``original_reply`` gives the reply exactly as
    received, from ``raw_reply_bytes`` when it had to be cleaned)."""
    return QueryRecord(
        _KIND_NAMES.get(msg.kind, ""), msg.backend, model=msg.model, prompt=msg.prompt,
        raw_reply=msg.raw_reply, parsed_json=msg.parsed_json, latency_s=float(msg.latency_s),
        cache_hit=msg.cache_hit, error=msg.error, attempt=int(msg.attempt),
        fallback=msg.fallback, repaired=msg.repaired, reasoning=msg.reasoning,
        request_id=int(msg.request_id), n_envs_served=int(msg.n_envs_served),
        n_states=int(msg.n_states), raw_reply_bytes=bytes(msg.raw_reply_bytes),
    )  # fmt: skip


def stop_to_msg(stop: Stop, *, run_id: str, sender: str, token: str = "") -> pb.Control:
    return pb.Control(header=header(run_id, sender), command=pb.Control.COMMAND_STOP,
                      reason=_t(stop.reason), token=_t(token))  # fmt: skip


# ---- one entry per topic: what the transports call ---------------------------------------------
def encode(topic: topics.Topic, data, spec: WorldSpec, *, run_id: str, sender: str) -> list:
    """The message(s) of ``data`` published on ``topic`` (a list: an episode batch or a
    rollout's frames are several messages)."""
    kw = {"run_id": run_id, "sender": sender}
    name = topic.name
    if name == "rollout":
        return [rollout_to_msg(data, run_id, sender)]
    if name == "policy":
        return [policy_to_msg(data, run_id, sender)]
    if name == "inventory":
        return [requests_to_msg(data, spec, **kw)]
    if name == "assignment":
        return [assignment_to_msg(data, spec, **kw)]
    if name == "stats":
        return [stats_to_msg(data, spec, **kw)]
    if name == "weights":
        return [weights_to_msg(data, **kw)]
    if name == "query_log":
        return [query_log_to_msg(data, **kw)]
    if name == "world":
        msg = world_to_msg(data)
        msg.header.CopyFrom(header(run_id, sender))
        return [msg]
    if name in ("episode", "frame"):
        msgs = episodes_to_msgs(data, spec) if name == "episode" else frames_to_msgs(data, spec)
        for m in msgs:
            m.header.CopyFrom(header(run_id, sender))
        return msgs
    if name == "control":
        return [stop_to_msg(data, **kw)]
    raise ValueError(f"no encoder for topic {name!r}")


def decode(topic: topics.Topic, msg, spec: WorldSpec):
    """The data a role receives on ``topic`` (ValueError when the message is not usable)."""
    name = topic.name
    if name == "rollout":
        return rollout_from_msg(msg, spec)
    if name == "policy":
        return policy_from_msg(msg)
    if name == "inventory":
        return report_from_msg(msg, spec)
    if name == "assignment":
        return assignment_from_msg(msg, spec)
    if name == "stats":
        return stats_from_msg(msg, spec)
    if name == "weights":
        return weights_from_msg(msg, spec)
    if name == "query_log":
        return query_log_from_msg(msg)
    raise ValueError(f"no decoder for topic {name!r}")


def sender_name(service: str, worker: int | None = None) -> str:
    return f"{service}-{worker}" if worker is not None else f"{service}@{os.getpid()}"
