"""The data that crosses roles: what a sim, the commander and the learner hand each other.

Plain dataclasses and enums, no bus, no protobuf (``dagcraft/codec.py`` turns each into its
``dagcraft.v1`` message and back). Every role imports these from here, so no role imports
another to learn the shape of what it receives. The rollout (sim -> learner) lives beside
them in ``dagcraft/rollout.py``; the run config in ``dagcraft/config.py``.

The enums are the one Python definition of ``dagcraft.v1.Trigger`` and ``dagcraft.v1.Source``
(a test checks that names and values match the schema).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dagcraft.text import clean_text, from_lossless_bytes, lossless_bytes


class Trigger(enum.IntEnum):
    """Why an agent needs a new option (``dagcraft.v1.Trigger``)."""

    NONE = 0  # the agent keeps its option
    SUCCESS = 1  # its option reached its subgoal
    STALE = 2  # its option ran stale_steps without success
    RESET = 3  # a new episode: every agent needs a first option


class Source(enum.IntEnum):
    """Who produced an assignment (``dagcraft.v1.Source``)."""

    UNSPECIFIED = 0
    ORACLE = 1  # the DAG oracle
    LLM = 2  # a fresh LLM reply
    CACHE = 3  # a cached LLM reply for an identical state
    FALLBACK = 4  # a fallback rule after an LLM failure, timeout or invalid reply


# ---- sim -> commander -> sim (Meta-Controller, chapter 6) ---------------------------------------
@dataclass
class Requests:
    """Envs that need new options now (arrays aligned on env)."""

    env_ids: np.ndarray  # (k,)
    request_ids: np.ndarray  # (k,) uint64
    bits: np.ndarray  # (k,) inventory bit sets
    options: np.ndarray  # (k, A) current options
    ages: np.ndarray  # (k, A)
    triggers: np.ndarray  # (k, A) Trigger values

    def __len__(self) -> int:
        return len(self.env_ids)


@dataclass
class Report:
    """One sim worker's requests as it sends them: env ids are global (shard offset added)."""

    worker: int
    requests: Requests
    env_step: int = 0  # the worker's env steps so far
    policy_version: int = 0  # the policy its envs act with


@dataclass(frozen=True)
class State:
    """What a decision depends on: one distinct state of a request batch."""

    bits: int
    options: tuple[int, ...]
    triggers: tuple[int, ...]
    ages: tuple[int, ...] = field(compare=False, hash=False, default=())


@dataclass
class Decision:
    options: tuple[int, ...]
    source: int  # a Source
    reasoning: str = ""


@dataclass
class Answer:
    """The commander's answer to (part of) a report: one row per env it decides."""

    env_ids: np.ndarray  # (k,) global env ids
    request_ids: np.ndarray  # (k,) the requests answered
    options: np.ndarray  # (k, A); -1 keeps an agent's option
    sources: np.ndarray  # (k,) Source per env
    n_states: int = 0  # distinct states decided
    worker: int = 0  # the sim worker it goes to
    latency_s: float = 0.0  # time the commander took for this part
    reasoning: str = ""  # the backend's name, or its reasoning


@dataclass
class QueryRecord:
    """One entry of the commander's query log (a ``CommanderQueryLog`` message): a backend
    call, a cache hit, a fallback, or (``kind="assignment"`` with no prompt) the summary of an
    answer a non-LLM backend gave."""

    kind: str  # "assignment" | "repair" | "weights"
    backend: str
    model: str = ""
    prompt: str = ""
    raw_reply: str = ""  # valid UTF-8 (``dagcraft.text.clean_text`` of what the backend sent)
    parsed_json: str = ""
    latency_s: float = 0.0
    cache_hit: bool = False
    error: str = ""
    attempt: int = 1
    fallback: bool = False
    repaired: bool = False
    reasoning: str = ""
    request_id: int = 0
    n_envs_served: int = 0
    n_states: int = 1
    #: The reply as received when ``raw_reply`` had to be cleaned, else empty
    #: (``dagcraft.text.lossless_bytes``: UTF-8, lone surrogates in their 3-byte form).
    raw_reply_bytes: bytes = b""

    def set_reply(self, raw: str) -> str:
        """Keep the backend's reply ``raw``: as valid UTF-8 text in ``raw_reply`` and, when that
        changed it, losslessly in ``raw_reply_bytes``. Returns the text (what to parse)."""
        self.raw_reply = clean_text(raw)
        self.raw_reply_bytes = b"" if self.raw_reply == raw else lossless_bytes(raw)
        return self.raw_reply

    @property
    def original_reply(self) -> str:
        """The reply exactly as received (``raw_reply`` unless it had to be cleaned)."""
        return from_lossless_bytes(self.raw_reply_bytes) if self.raw_reply_bytes else self.raw_reply


# ---- learner -> sims, commander -> sims ------------------------------------------------------
@dataclass
class PolicyUpdate:
    """The actor's weights after an update (version = updates done)."""

    version: int
    state_dict: dict[str, Any]  # name -> torch tensor (a copy: the learner keeps training)
    incarnation: int = 0  # random id of the learner's run of the process: a new one restarted
    # Set on a republish while the learner waits: the workers whose rollout it still lacks.
    # A sim named here that is itself waiting for a newer policy lost its rollout on the way
    # (a router outage drops what is published meanwhile): it sends a new one.
    waiting_for: tuple[int, ...] = ()


@dataclass
class WeightUpdate:
    """The Mixing Board's weights in force from ``update`` on (thesis 5.5-5.7), with lambda_t."""

    update: int  # the first update these weights apply to
    subtasks: list[str]  # the world's target names, in order
    ema_weights: list[float]  # the weights in force (sum = budget_k)
    shaping_lambda: float  # lambda_t of eq. 25
    budget_k: float = 0.0
    intervention_id: int = 0  # 0: no intervention at this update
    raw_logits: list[float] = field(default_factory=list)
    softmax_weights: list[float] = field(default_factory=list)
    reasoning: str = ""
    trigger: str = ""  # "plateau" / "failsafe" / "rollback" / ""
    rolled_back: bool = False


@dataclass
class Stop:
    """The run is over (the learner spent its budget or reached its goal rate)."""

    reason: str


# ---- records (to the monitor and the recording) ----------------------------------------------
@dataclass
class Episodes:
    """The episodes that ended during one rollout of one sim worker."""

    worker: int
    env_offset: int
    episodes: dict[str, np.ndarray]  # final_bits, final_return, final_length, game_over, env_id


@dataclass
class Frames:
    """Env 0 of a sim worker's shard, every step of one rollout (for the dashboard and replay)."""

    worker: int
    env_offset: int
    raw: dict[str, np.ndarray]  # the rollout's raw state, (T+1, N, ...)
    options: np.ndarray  # (T+1, N, A)
    env_rewards: np.ndarray  # (T, N)
    dones: np.ndarray  # (T, N)
