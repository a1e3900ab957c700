"""The oracle: a planner derived from the world spec's DAG (the thesis's "programmed baseline",
7.4.2, and the labeller of the fine-tuning dataset, 6.9.1).

Nothing here names an item: the plan follows from the spec. For an inventory it walks the
feasible subtasks the goal still needs (``WorldSpec.still_needed``: traps are never chosen, nor
a prerequisite of an item already had) in topological order and gives each one to free
responsible agents, as many
as the subtask needs in its zone (a cooperative subtask is only started when enough agents are
free to do it together). An agent left without a subtask joins a subtask it is responsible
for that a partner took (e.g. both craft the pickaxe, both fight the enemy); otherwise it idles.
"""

from __future__ import annotations

import numpy as np

from dagcraft.world import WorldSpec


def oracle_plan(spec: WorldSpec, bits: int) -> tuple[int, ...]:
    """Option index per agent for the inventory ``bits``."""
    free = list(range(spec.n_agents))
    plan: dict[int, int] = {}
    taken: list = []
    needed = spec.still_needed(bits)
    useful = [s for s in spec.available(bits) if s.name in needed]
    for sub in sorted(useful, key=lambda s: spec.topo_order.index(s.name)):
        eligible = [a for a in sub.agents if a in free]
        if not eligible or len(eligible) < sub.agents_required:
            continue
        for a in eligible[: sub.agents_required]:
            plan[a] = spec.option_index[sub.option]
            free.remove(a)
        taken.append(sub)
        if not free:
            break
    for a in list(free):
        joined = next((s for s in taken if a in s.agents), None)
        plan[a] = spec.option_index[joined.option] if joined is not None else spec.idle_index
    return tuple(plan[a] for a in range(spec.n_agents))


class OraclePlanner:
    """The oracle as a lookup table over every inventory (2**items entries, built once)."""

    name = "oracle"

    def __init__(self, spec: WorldSpec):
        self.spec = spec
        n = 1 << len(spec.items)
        self.table = np.array([oracle_plan(spec, b) for b in range(n)], np.intp).reshape(
            n, spec.n_agents
        )

    def plan(self, bits: np.ndarray) -> np.ndarray:
        """(k,) inventories -> (k, A) options."""
        return self.table[bits]
