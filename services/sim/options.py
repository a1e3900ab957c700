"""The Meta-Controller's option controller (thesis 6.3 and 6.7): one option per env and agent.

Per env and agent it tracks the active option's age and decides when the commander must be
asked for new options:

- success: the option's item was gained (by either agent: the inventory is shared);
- staleness: the option ran ``stale_steps`` steps without success (IDLE is never stale);
  with ``staleness="progress"`` it must also have made no progress toward its target (no new
  best potential for ``progress_window`` steps), so a long walk is not taken for a mistake;
- a trigger is latched until the env may query: not while it awaits an answer (pending) nor
  during the ``cooldown`` steps after an answer; so a success during a cooldown is asked about
  when the cooldown ends, not lost.

An env awaiting an answer is paused by the caller (not stepped, its transitions masked), so the
decision applies to the state it was made for. Answers carry the request id they answer; an
answer to a superseded request is ignored.
"""

from __future__ import annotations

import numpy as np

from dagcraft.contracts import Requests, Trigger
from dagcraft.world import WorldSpec

# plain ints of the Trigger enum for the hot path (numpy compares an IntEnum ~6x slower)
NONE, SUCCESS, STALE = int(Trigger.NONE), int(Trigger.SUCCESS), int(Trigger.STALE)


class OptionController:
    def __init__(
        self,
        spec: WorldSpec,
        options: np.ndarray,
        *,
        stale_steps: int = 150,
        cooldown: int = 50,
        staleness: str = "fixed",
        progress_window: int = 50,
    ):
        """``options`` is the (N, A) array the simulator's observations read (``sim.options``);
        the controller writes assignments into it."""
        if staleness not in ("fixed", "progress"):
            raise ValueError(f"staleness must be 'fixed' or 'progress', got {staleness!r}")
        self.spec = spec
        self.options = options
        n, a = options.shape
        self.stale_steps, self.cooldown_steps = stale_steps, cooldown
        self.staleness, self.progress_window = staleness, progress_window
        self.age = np.zeros((n, a), np.int32)
        self.cooldown = np.zeros(n, np.int32)
        self.pending = np.zeros(n, bool)
        self.trigger = np.zeros((n, a), np.int8)
        self.request_id = np.zeros(n, np.uint64)
        self.best_phi = np.full((n, a), -np.inf, np.float32)
        self.since_best = np.zeros((n, a), np.int32)
        self._next_request = 1
        self._produces = np.array([o.produces_bit for o in spec.options], np.intp)
        self._idle = np.array([o.is_idle for o in spec.options], bool)
        self.counters = {"queries": 0, "successes": 0, "stale": 0, "ignored_answers": 0}

    def reset_envs(self, ids: np.ndarray) -> None:
        """Envs that started a new episode (their options are the world's initial ones)."""
        self.options[ids] = self.spec.initial_option_indices
        self.age[ids] = 0
        self.cooldown[ids] = 0
        self.pending[ids] = False
        self.trigger[ids] = NONE
        self.request_id[ids] = 0
        self.best_phi[ids] = -np.inf
        self.since_best[ids] = 0

    def success(self, gained: np.ndarray, options: np.ndarray) -> np.ndarray:
        """(N, A) bool: the option each agent acted under gained its item this step."""
        return (gained[:, None] & self._produces[options]) != 0

    def after_step(
        self,
        stepped: np.ndarray,
        success: np.ndarray,
        done_ids: np.ndarray,
        bits: np.ndarray,
        phi: np.ndarray | None = None,
    ) -> Requests | None:
        """Advance the clocks of the ``stepped`` envs (bool, N), latch triggers, and return the
        envs that must query now (marked pending), or None. ``done_ids`` are envs the step
        auto-reset, ``bits`` the inventories (after the step), ``phi`` (N, A) the potentials
        toward each option's target (for progress-aware staleness)."""
        self.age += stepped[:, None]
        np.subtract(self.cooldown, stepped, out=self.cooldown)
        np.maximum(self.cooldown, 0, out=self.cooldown)
        if self.staleness == "progress":
            if phi is None:
                raise ValueError("staleness='progress' needs the potentials (phi) every step")
            better = (phi > self.best_phi + 1e-3) & stepped[:, None]
            np.copyto(self.best_phi, phi, where=better)
            self.since_best += stepped[:, None]
            self.since_best[better] = 0
        if success.any():
            self.trigger[success] = SUCCESS
            self.counters["successes"] += int(success.sum())
        stale = (self.age >= self.stale_steps) & ~self._idle[self.options] & (self.trigger == NONE)
        if self.staleness == "progress":
            stale &= self.since_best >= self.progress_window
        if stale.any():
            self.trigger[stale] = STALE
            self.counters["stale"] += int(stale.sum())
        if len(done_ids):
            self.reset_envs(done_ids)
        ready = (self.trigger != NONE).any(axis=1) & ~self.pending & (self.cooldown == 0)
        if not ready.any():
            return None
        ids = np.flatnonzero(ready)
        rid = np.arange(self._next_request, self._next_request + len(ids), dtype=np.uint64)
        self._next_request += len(ids)
        self.request_id[ids] = rid
        self.pending[ids] = True
        self.counters["queries"] += len(ids)
        return Requests(
            env_ids=ids,
            request_ids=rid,
            bits=bits[ids].copy(),
            options=self.options[ids].copy(),
            ages=self.age[ids].copy(),
            triggers=self.trigger[ids].copy(),
        )

    def apply(self, env_ids: np.ndarray, request_ids: np.ndarray, options: np.ndarray) -> int:
        """Apply answers; ``options`` (k, A), -1 keeps an agent's option. Returns how many
        answers were current (the others answered a superseded request and are ignored)."""
        current = self.pending[env_ids] & (self.request_id[env_ids] == request_ids)
        self.counters["ignored_answers"] += int((~current).sum())
        ids, opts = env_ids[current], options[current]
        self.options[ids] = np.where(opts >= 0, opts, self.options[ids])
        self.age[ids] = 0
        self.trigger[ids] = NONE
        self.pending[ids] = False
        self.cooldown[ids] = self.cooldown_steps
        self.best_phi[ids] = -np.inf
        self.since_best[ids] = 0
        return len(ids)

    def state_dict(self) -> dict:
        keys = ("age", "cooldown", "pending", "trigger", "request_id", "best_phi", "since_best")
        out = {k: getattr(self, k).copy() for k in keys}
        out["next_request"] = self._next_request
        out["counters"] = dict(self.counters)
        return out

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            if k == "next_request":
                self._next_request = int(v)
            elif k == "counters":
                self.counters = dict(v)
            else:
                getattr(self, k)[...] = v
