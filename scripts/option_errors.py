"""Where a fine-tuned commander's wrong option assignments go wrong, from `dagcraft finetune eval
--json` outputs of a scaffolded (plan or walk) adapter: for each options example, is its
checklist right (every item count, every ready/blocked verdict, against the state's truth)
and did the reply still miss? Then the plan is where it failed, and the miss is classified
further: a wrong ``needed`` call (the walk's flag of an item, or the plan's ``not needed`` /
``by`` of an option, against ``WorldSpec.still_needed``), a wrong ``join`` (a leftover agent
not joining the first subtask taken that it may join), or ``plan other``.

    python scripts/option_errors.py docs/results/finetune/verdicts_copy_2026-12-24_seed*.json

World files are looked up by name in ``--worlds`` (default: the general adapter's held-out
worlds and worlds/). Prints, per file and overall, the examples counted by outcome (match,
wrong, infeasible) and by the first thing wrong (count, verdict, needed, join, plan other),
and, with ``--show``, each miss whose checklist is right.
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


def plan_error(text: str, spec) -> str:
    """For a reply whose checklist is right: 'needed', 'join' or 'plan other'."""
    have = {m.group(1) for seg in text.split(". Feasible")[0].split("; ")
            if (m := SEG.match(seg.strip())) and m.group(2) == "1"}  # fmt: skip
    bits = spec.bits(have)
    needed = spec.still_needed(bits)
    items = {spec.subtask_by_name[n].produces for n in needed}
    options = {spec.subtask_by_name[n].option for n in needed}
    if " Needed: " in text:
        walk = text.split(" Needed: ", 1)[1].split(". Plan:")[0]
        for line in walk.split("; "):
            item, *_, flag = line.split()
            if flag != "had" and (flag == "1") != (item in items):
                return "needed"
    plan = text.split("Plan:", 1)[-1]
    for opt, call in re.findall(r"([A-Z_]+) (not needed|by)", plan):
        if (call == "by") != (opt in options):
            return "needed"
    for rest in re.findall(r"(?:Rest:|;) (\d+) may join ([A-Z_, ]+) -> (\w+)", plan):
        if rest[2] != rest[1].split(", ")[0]:
            return "join"
    taken = [(opt, who.split()) for opt, who, got in
             re.findall(r"([A-Z_]+) by ([\d ]+?)(?: x\d+)? free [\d ]+-> ([\d ]+|wait)", plan)
             if got != "wait"]  # fmt: skip
    for agent, joined in re.findall(r"(?:Rest:|;) (\d+) joins ([A-Z_]+)", plan):
        first = next((opt for opt, who in taken if agent in who), None)
        if joined != first:
            return "join"
    return "plan other"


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
                if out != "match" and why == "checklist right":
                    why = plan_error(reply["dag_check"], spec)
                counts[f"{out}: {why}"] += 1
                if args.show and out != "match" and why in ("needed", "join", "plan other"):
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
