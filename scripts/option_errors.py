"""Where a fine-tuned commander's wrong option assignments go wrong, from `dagcraft finetune eval
--json` outputs of a scaffolded (plan) adapter: for each options example, is its checklist
right (every item count, every ready/blocked verdict, against the state's truth) and did the
reply still miss (then the plan step, which option the goal needs and who takes it, is where
it failed)?

    python scripts/option_errors.py docs/results/finetune/verdicts_copy_2026-12-24_seed*.json

World files are looked up by name in ``--worlds`` (default: the general adapter's held-out
worlds and worlds/). Prints, per file and overall, the examples counted by outcome (match,
wrong, infeasible) and by the first thing wrong (count, verdict, or "checklist right"), and,
with ``--show``, each miss whose checklist is right.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import re

from dagcraft.world import load_world

SEG = re.compile(
    r"(\w+) ([01]) (done|ready(?: [A-Z_]+)?|needs (.*?) (ready|blocked)(?: [A-Z_]+)?)$"
)
DEFAULT_WORLDS = ("finetune/adapters/smollm2-general/heldout-worlds/*.yaml", "worlds/*.yaml",
                  "worlds/suite/*.yaml")  # fmt: skip


def first_error(text: str, have: set[str]) -> str:
    """'count', 'verdict' or 'checklist right' for one reply's ``dag_check``."""
    bad_count = bad_verdict = False
    for seg in text.split(". Feasible")[0].split("; "):
        m = SEG.match(seg.strip())
        if not m:
            continue
        bad_count |= (m.group(2) == "1") != (m.group(1) in have)
        if m.group(4) is not None:
            needs = re.findall(r"(\w+) ([01])", m.group(4))
            bad_verdict |= (m.group(5) == "ready") != all(n in have for n, _ in needs)
    return "count" if bad_count else "verdict" if bad_verdict else "checklist right"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("evals", nargs="+", help="finetune eval --json outputs")
    p.add_argument("--worlds", nargs="*", default=list(DEFAULT_WORLDS), help="world file globs")
    p.add_argument(
        "--mode", default="scaffold", help="the decoding mode to read (default scaffold)"
    )
    p.add_argument("--show", action="store_true", help="print the misses whose checklist is right")
    args = p.parse_args(argv)
    worlds = {}
    for pattern in args.worlds:
        for f in glob.glob(pattern):
            spec = load_world(f)
            worlds.setdefault(spec.name, spec)
    total: collections.Counter = collections.Counter()
    for path in args.evals:
        with open(path) as f:
            data = json.load(f)
        counts: collections.Counter = collections.Counter()
        for model in data["models"].values():
            for e in model.get("examples", []):
                if e["kind"] != "options" or args.mode not in e:
                    continue
                spec = worlds[e["world"]]
                have = set(spec.names(e["bits"]))
                out = e[args.mode]["outcome"]
                try:
                    reply = json.loads(e[args.mode]["reply"])
                    why = first_error(reply["dag_check"], have)
                except (ValueError, KeyError, TypeError):
                    counts[f"{out}: no checklist"] += 1
                    continue
                counts[f"{out}: {why}"] += 1
                if args.show and out != "match" and why == "checklist right":
                    label = [spec.options[i].name for i in e["label"]]
                    got = [reply.get(f"agent_{i}_option") for i in range(spec.n_agents)]
                    plan = reply["dag_check"].split("Feasible", 1)[-1]
                    print(f"{e['world']}: label {label}, reply {got}\n    Feasible{plan}")
        print(path, dict(sorted(counts.items())))
        total.update(counts)
    print("all", dict(sorted(total.items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
