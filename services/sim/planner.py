"""The Mixing Board's DAG-conditional planner (thesis 5.2), compiled to a lookup table.

For the shared inventory and the current weight vector ``w`` (one weight per target), agent
i's goal is ``argmax_{j in F_i(x)} R_base_j * w_j`` (eq. 17), where ``F_i(x)`` are the targets
with a feasible subtask agent i is responsible for (on the goal's path: one the goal still
needs, ``WorldSpec.still_needed``; in a world where no item is ever lost that is every feasible
one, as in the thesis's). Cooperative override, taking the agents
from the best-scoring down: when an agent's goal is a cooperative target (one of its subtasks
names several responsible agents, like the thesis's workbench, bridge and enemy), every agent
not yet placed for which that target is feasible is pulled to it too (with two agents: the
better-scoring agent's cooperative goal pulls its partner). The weights change only at update boundaries, so the whole
mapping inventory -> goals is recomputed then (2**items entries) and a step is one gather.
"""

from __future__ import annotations

import numpy as np

from dagcraft.world import WorldSpec


class GoalPlanner:
    def __init__(self, spec: WorldSpec):
        self.spec = spec
        n_inv, a, t = 1 << len(spec.items), spec.n_agents, len(spec.targets)
        # feasible[bits, agent, target]: a subtask of the target is available to the agent and,
        # if it is on the goal's path, still needed (an input a trap used up is not made again
        # unless something missing needs it); traps stay candidates: weighing them is the
        # commander's call
        feasible = np.zeros((n_inv, a, t), bool)
        for bits in range(n_inv):
            needed = spec.still_needed(bits)
            for sub in spec.available(bits):
                if sub.name in spec.goal_relevant and sub.name not in needed:
                    continue
                ti = spec.target_index[sub.target]
                for agent in sub.agents:
                    feasible[bits, agent, ti] = True
        self.feasible = feasible
        self.base = np.array([tg.base_reward for tg in spec.targets], np.float64)
        self.cooperative = np.array(
            [
                any(len(spec.subtask_by_name[s].agents) > 1 for s in tg.subtasks)
                for tg in spec.targets
            ]
        )
        self.table = np.full((n_inv, a), -1, np.intp)
        self.weights: np.ndarray | None = None  # the weights the table was made for

    def set_weights(self, weights: np.ndarray) -> np.ndarray:
        """Recompute the goal of every agent for every inventory; returns the table."""
        w = np.asarray(weights, np.float64)
        if w.shape != self.base.shape:
            raise ValueError(f"expected {self.base.shape[0]} weights, got {w.shape}")
        score = np.where(self.feasible, self.base * w, -np.inf)  # (inv, A, T)
        best = score.argmax(axis=2)
        best_score = np.take_along_axis(score, best[..., None], axis=2)[..., 0]
        goals = np.where(np.isfinite(best_score), best, -1)
        # cooperative override, best-scoring agent first: an agent whose goal is a cooperative
        # target pulls every agent not yet placed for which that target is feasible too
        rows = np.arange(len(goals))
        order = np.argsort(-best_score, axis=1, kind="stable")  # (inv, A), ties: lower index
        placed = np.zeros_like(goals, dtype=bool)
        for rank in range(self.spec.n_agents):
            lead = order[:, rank]
            g = goals[rows, lead]
            free = ~placed[rows, lead]
            coop = free & (g >= 0) & self.cooperative[np.maximum(g, 0)]
            placed[rows, lead] = True
            for b in range(self.spec.n_agents):
                pull = coop & ~placed[:, b] & self.feasible[rows, b, np.maximum(g, 0)]
                goals[pull, b] = g[pull]
                placed[pull, b] = True
        self.table = goals
        self.weights = w.copy()
        return goals

    def goals(self, bits: np.ndarray) -> np.ndarray:
        return self.table[bits]
