"""Ask an HRL commander for given states of a world and print its decision, the oracle's and
the reply itself: what it answered where a run stalled (e.g. every prerequisite of the goal
done, the goal at 0%).

    python scripts/probe_states.py configs/hrl_smollm2_general_walk.yaml WORLD.yaml \
        "amber lichen keystone" "amber lichen keystone harp ward"

Each state is the subtasks done (space-separated names); the prompt is the commander's own
(initial options, no trigger), on ``WORLD`` instead of the config's world. The hf backends load
SmolLM2 and the adapter (~10 s), then take seconds per state.
"""

from __future__ import annotations

import argparse

from dagcraft.config import load_config
from dagcraft.contracts import State
from dagcraft.services.commander.llm import LLMBackend, client_from_config, settings_from_config
from dagcraft.services.commander.oracle import oracle_plan
from dagcraft.world import load_world


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("world", help="a world file")
    ap.add_argument("states", nargs="+", help="the subtasks done, space-separated, per state")
    ap.add_argument("--adapter", default=None, help="override commander.adapter")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    cfg.world = args.world
    if args.adapter:
        cfg.commander.adapter = args.adapter
    spec = load_world(args.world)
    client = client_from_config(cfg.commander)
    names = lambda opts: " ".join(spec.options[o].name for o in opts)  # noqa: E731
    for state in args.states:
        backend = LLMBackend(spec, client, settings_from_config(cfg))  # a fresh cache each
        bits = spec.bits([spec.subtask_by_name[n].produces for n in state.split()])
        dec = backend.decide([State(bits, (), ())])[0]
        print(f"state: {state}\n  decision: {names(dec.options)} ({dec.source.name.lower()})"
              f"\n  oracle:   {names(oracle_plan(spec, bits))}")  # fmt: skip
        for rec in backend.drain_records():
            print(
                f"  {rec.kind} reply: {rec.raw_reply}"
                + (f"\n  error: {rec.error}" if rec.error else "")
            )


if __name__ == "__main__":
    main()
