"""Ask an HRL LLM commander for a few states of its world, with and without a semantic shift's
aliases, and print each decision beside the oracle's: does the rename change the answers?

    python scripts/probe_alias.py configs/hrl_smollm2_general_shift_gen.yaml \
        "cobalt amber moss" "cobalt amber moss reliquary astrolabe spindle"

Each state is the subtasks done (space-separated names); the prompt is the commander's own
(initial options, no trigger). The config's ``shift.aliases`` are the rename. Needs the
config's backend (the hf ones load SmolLM2 and the adapter: ~10 s, then seconds per state).
"""

from __future__ import annotations

import argparse

from dagcraft.config import load_config
from dagcraft.contracts import State
from dagcraft.services.commander.llm import LLMBackend, client_from_config, settings_from_config
from dagcraft.services.commander.oracle import oracle_plan
from dagcraft.world import load_world


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config")
    ap.add_argument("states", nargs="+", help="the subtasks done, space-separated, per state")
    args = ap.parse_args()
    cfg = load_config(args.config)
    spec = load_world(cfg.world)
    if not cfg.shift.aliases:
        raise SystemExit(f"{args.config} has no shift.aliases")
    client = client_from_config(cfg.commander)
    names = lambda opts: " ".join(spec.options[o].name for o in opts)  # noqa: E731
    for aliased in (False, True):
        backend = LLMBackend(spec, client, settings_from_config(cfg))
        if aliased:
            for target, display in cfg.shift.aliases.items():
                backend.set_alias(target, display)
        for state in args.states:
            bits = spec.bits([spec.subtask_by_name[n].produces for n in state.split()])
            dec = backend.decide([State(bits, (), ())])[0]
            print(f"{'renamed' if aliased else 'plain  '} | {state} | {names(dec.options)} | "
                  f"oracle {names(oracle_plan(spec, bits))} | source {dec.source}")  # fmt: skip


if __name__ == "__main__":
    main()
