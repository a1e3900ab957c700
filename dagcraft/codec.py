"""Conversions between the cores' data (rollouts, requests, answers, weights, stats) and the
``dagcraft.v1`` protobuf messages. The services use these; the cores never import protobuf.

Every ``*_from_msg`` validates what it reads (names, dtypes, shapes, ranges) and raises
``ValueError`` with what was wrong, so a service can reject a bad message and keep running.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from itertools import count

import numpy as np
import torch

from dagcraft.layout import state_from_raw
from dagcraft.proto import pack_array, pb, unpack_array
from dagcraft.rollout import Rollout
from dagcraft.world import WorldSpec

_SEQ = count(1)


def header(run_id: str, sender: str) -> pb.Header:
    return pb.Header(run_id=run_id, sender=sender, seq=next(_SEQ), stamp_ns=time.time_ns())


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
    )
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
    n_ep = arrays.get("ep.final_bits", np.zeros(0)).shape[0]
    episodes = {k: get(f"ep.{k}", (n_ep,), d) for k, d in _EPISODES.items()}
    return Rollout(
        state=state_from_raw(spec, raw),
        options=options,
        actions=actions,
        policy_version=int(msg.policy_version),
        worker=int(msg.worker),
        episodes=episodes,
        raw=raw,
        env_offset=int(msg.env_offset),
        **per_agent,
        **per_env,
    )


def concat_rollouts(parts: list[Rollout]) -> Rollout:
    """Join shards of one update along the env axis (the learner waits for all of them)."""
    if len(parts) == 1:
        return parts[0]
    parts = sorted(parts, key=lambda r: r.env_offset)
    cat = {k: np.concatenate([getattr(p, k) for p in parts], axis=1)
           for k in ("state", "options", "actions", "logp", "rewards", "env_rewards", "dones", "masks")}  # fmt: skip
    episodes = {k: np.concatenate([p.episodes[k] + (p.env_offset if k == "env_id" else 0) for p in parts])
                for k in parts[0].episodes}  # fmt: skip
    raw = {k: np.concatenate([p.raw[k] for p in parts], axis=1) for k in parts[0].raw}
    return Rollout(
        **cat,
        policy_version=min(p.policy_version for p in parts),
        worker=-1,
        episodes=episodes,
        raw=raw,
    )


# ---- policy weights ---------------------------------------------------------------------------
def policy_to_msg(
    state_dict: Mapping[str, torch.Tensor], version: int, run_id: str, sender: str
) -> pb.PolicyWeights:
    msg = pb.PolicyWeights(
        header=header(run_id, sender), version=version, format="torch-state-dict/float32"
    )
    for name, tensor in state_dict.items():
        msg.tensors.append(pack_array(name, tensor.detach().cpu().numpy()))
    return msg


def policy_from_msg(
    msg: pb.PolicyWeights, reference: Mapping[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Tensors of a PolicyWeights message, checked against the receiving actor's state dict."""
    out = {}
    for t in msg.tensors:
        a = unpack_array(t)
        if t.name not in reference:
            raise ValueError(f"policy: unexpected tensor {t.name!r}")
        if tuple(reference[t.name].shape) != a.shape:
            raise ValueError(
                f"policy: {t.name} has shape {a.shape}, expected {tuple(reference[t.name].shape)}"
            )
        if not np.isfinite(a).all():
            raise ValueError(f"policy: {t.name} has non-finite values")
        out[t.name] = torch.from_numpy(a.astype(np.float32, copy=False))
    missing = set(reference) - set(out)
    if missing:
        raise ValueError(f"policy: missing tensors {sorted(missing)}")
    return out


# ---- commander traffic ------------------------------------------------------------------------
def requests_to_msg(req, spec: WorldSpec, *, worker: int, env_offset: int, env_step: int,
                    policy_version: int, run_id: str, sender: str) -> pb.InventoryReport:  # fmt: skip
    inv = ((req.bits[:, None] >> np.arange(len(spec.items))) & 1).astype(np.uint32)
    return pb.InventoryReport(
        header=header(run_id, sender),
        env_step=env_step,
        policy_version=policy_version,
        worker=worker,
        n_agents=spec.n_agents,
        n_items=len(spec.items),
        env_ids=(req.env_ids + env_offset).tolist(),
        request_ids=req.request_ids.tolist(),
        inventory=inv.reshape(-1).tolist(),
        options=req.options.reshape(-1).tolist(),
        option_age=req.ages.reshape(-1).tolist(),
        triggers=req.triggers.reshape(-1).tolist(),
    )


#: Largest ``Trigger`` value (proto3 enums are open: a sender may put any number there).
_MAX_TRIGGER = max(pb.Trigger.values())


def report_from_msg(msg: pb.InventoryReport, spec: WorldSpec) -> dict[str, np.ndarray]:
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
    return {
        "env_ids": np.array(msg.env_ids, np.int64),
        "request_ids": np.array(msg.request_ids, np.uint64),
        "bits": (inv << np.arange(n_items)).sum(axis=1),
        "options": options,
        "ages": np.array(msg.option_age, np.int64).reshape(k, a),
        "triggers": triggers,
    }


def assignment_to_msg(answer, spec: WorldSpec, *, run_id: str, sender: str, latency_s: float = 0.0,
                      reasoning: str = "") -> pb.OptionAssignment:  # fmt: skip
    return pb.OptionAssignment(
        header=header(run_id, sender),
        request_ids=[int(r) for r in answer.request_ids],
        env_ids=[int(e) for e in answer.env_ids],
        n_agents=spec.n_agents,
        options=answer.options.reshape(-1).tolist(),
        sources=[int(s) for s in answer.sources],
        reasoning=reasoning,
        latency_s=latency_s,
    )


def assignment_from_msg(
    msg: pb.OptionAssignment, spec: WorldSpec
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k, a = len(msg.env_ids), spec.n_agents
    if len(msg.request_ids) != k or len(msg.options) != k * a or msg.n_agents != a:
        raise ValueError("assignment: request_ids/env_ids/options lengths disagree")
    options = np.array(msg.options, np.int64).reshape(k, a)
    if (options < -1).any() or (options >= len(spec.options)).any():
        raise ValueError("assignment: option out of range")
    return np.array(msg.env_ids, np.int64), np.array(msg.request_ids, np.uint64), options


# ---- stats --------------------------------------------------------------------------------------
def stats_to_msg(s: dict, spec: WorldSpec, *, run_id: str, sender: str) -> pb.TrainingStats:
    names = list(s["completion"])
    return pb.TrainingStats(
        header=header(run_id, sender),
        update=s["update"],
        env_steps=s["env_steps"],
        policy_version=s["policy_version"],
        subtasks=names,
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
    )


def episodes_to_msgs(ro: Rollout, spec: WorldSpec, *, worker: int) -> list[pb.EpisodeSummary]:
    """One EpisodeSummary per episode that ended during the rollout."""
    ep, goal = ro.episodes, spec.bits(spec.goal_subtasks)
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
            worker=worker, env_id=int(ep["env_id"][i]) + ro.env_offset,
            episode_return=float(ep["final_return"][i]), length=int(ep["final_length"][i]),
            subtasks_reached=reached, terminated=won or over, truncated=not (won or over),
            game_over=over, gold=int(won),
        ))  # fmt: skip
    return out


def sender_name(service: str, worker: int | None = None) -> str:
    return f"{service}-{worker}" if worker is not None else f"{service}@{os.getpid()}"
