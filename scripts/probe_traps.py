"""Ask an HRL LLM commander for the states of a world where a subtask the goal does not need is
feasible (a trap, or a prerequisite of an item already had: ``WorldSpec.still_needed``), and
count how often it sends an agent to one, beside the oracle (which never does): the plan's
`not needed` call, measured where it decides.

    python scripts/probe_traps.py configs/hrl_smollm2_general_walk.yaml \
        --world finetune/adapters/smollm2-general/heldout-worlds/gen-heldout-s900002-k3-d5-b2-t2.yaml \
        [--adapter DIR --scaffold plan] [--states 12] [--seed 0]

The prompt is the commander's own (initial options, no trigger); ``--adapter`` and
``--scaffold`` override the config's (to compare adapters on the same states). Prints one line
per state and the counts; every decision is the model's (``source`` says so, or names the
fallback).
"""

from __future__ import annotations

import argparse
import random

from dagcraft.config import load_config
from dagcraft.contracts import Source, State
from dagcraft.services.commander.llm import LLMBackend, client_from_config, settings_from_config
from dagcraft.services.commander.oracle import oracle_plan
from dagcraft.world import load_world


def trap_states(spec) -> list[int]:
    """Reachable inventories where some feasible subtask is not still needed (trap or not)."""
    out = []
    for bits in spec.reachable_inventories():
        needed = spec.still_needed(bits)
        if any(s.name not in needed for s in spec.available(bits)):
            out.append(bits)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("--world", required=True)
    ap.add_argument("--adapter", default=None)
    ap.add_argument("--scaffold", default=None)
    ap.add_argument("--states", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cfg = load_config(args.config)
    cfg.world = args.world
    if args.adapter:
        cfg.commander.adapter = args.adapter
    if args.scaffold:
        cfg.commander.scaffold = args.scaffold
    spec = load_world(cfg.world)
    states = trap_states(spec)
    random.Random(args.seed).shuffle(states)
    states = sorted(states[: args.states])
    backend = LLMBackend(spec, client_from_config(cfg.commander), settings_from_config(cfg))
    names = lambda opts: " ".join(spec.options[o].name for o in opts)  # noqa: E731
    took = equal = model = 0
    for bits in states:
        needed = spec.still_needed(bits)
        traps = {spec.option_index[s.option] for s in spec.available(bits) if s.name not in needed}
        dec = backend.decide([State(bits, (), ())])[0]
        oracle = oracle_plan(spec, bits)
        trap = any(o in traps for o in dec.options)
        took += trap
        equal += tuple(dec.options) == tuple(oracle)
        model += dec.source in (Source.LLM, Source.CACHE)
        print(f"{' '.join(spec.names(bits)) or '-'} | {names(dec.options)} | oracle {names(oracle)} | "
              f"unneeded taken {trap} | source {Source(dec.source).name}")  # fmt: skip
    print(f"{args.adapter or cfg.commander.adapter}: {len(states)} trap-feasible states of "
          f"{spec.name}: an unneeded subtask taken in {took}, the oracle's plan in {equal}, the model's own "
          f"decision in {model}")  # fmt: skip


if __name__ == "__main__":
    main()
