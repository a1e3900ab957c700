"""The one place the role drivers are connected to a transport (Sample Factory's
``connect_components``): what each role subscribes to. The services call it with the Zenoh
transport and their own driver; ``dagcraft train`` with the local transport and all three.

    sim        <- POLICY, ASSIGNMENT (its worker), WEIGHTS (Mixing runs)
    learner    <- ROLLOUT (every worker), WEIGHTS (Mixing runs, for TensorBoard)
    commander  <- INVENTORY (HRL runs), STATS (Mixing runs; HRL runs with a semantic shift)
"""

from __future__ import annotations

from dagcraft import topics


def connect(transport, *, sims=(), learner=None, commander=None) -> None:
    """Subscribe each given driver's inbound handlers on ``transport``."""
    for sim in sims:
        transport.subscribe(topics.POLICY, sim.on_policy)
        transport.subscribe(topics.ASSIGNMENT, sim.on_answer, worker=sim.worker.worker)
        if sim.worker.mixing:
            transport.subscribe(topics.WEIGHTS, sim.on_weights)
    if learner is not None:
        transport.subscribe(topics.ROLLOUT, learner.on_rollout)
        if learner.cfg.mode == "mixing":
            transport.subscribe(topics.WEIGHTS, learner.on_weights)
    if commander is not None:
        if commander.commander is not None:
            transport.subscribe(topics.INVENTORY, commander.on_report)
        if commander.wants_stats:
            transport.subscribe(topics.STATS, commander.on_stats)
