"""Each recorded Mixing Board weights query, answered again by the frontier policy (the
teacher of the general adapter's weights data) on the same situation report: what the
commander replied vs what its teacher would have.

    python scripts/weights_vs_teacher.py RUN_DIR/segment-000.mcap WORLD.yaml

Prints one block per query (the logits per ``w_<target>`` key, both reasonings) and the count
of replies whose logits equal the teacher's. Exact equality of logits is stricter than
``finetune eval``'s match (equal applied weights): a different logit on a locked target counts
here as a difference.
"""

from __future__ import annotations

import json
import sys

from dagcraft.proto import pb
from dagcraft.services.commander.mixing.policy import view_from_report, weights_reply
from dagcraft.services.monitor.recorder import read_messages
from dagcraft.world import load_world


def main(recording: str, world: str) -> int:
    spec = load_world(world)
    n = same = 0
    for rec in read_messages(recording):
        if rec.message_type != "dagcraft.v1.CommanderQueryLog":
            continue
        log = pb.CommanderQueryLog.FromString(rec.payload)
        if log.kind != pb.CommanderQueryLog.KIND_WEIGHTS:
            continue
        teacher = json.loads(weights_reply(spec, view_from_report(log.prompt, spec)))
        try:
            reply = json.loads(log.raw_reply)
        except json.JSONDecodeError:
            reply = {}
        keys = [k for k in teacher if k != "reasoning"]
        n += 1
        same += all(reply.get(k) == teacher[k] for k in keys)
        print(f"query {n} ({log.backend} {log.model}, {log.latency_s:.1f} s)")
        print("  teacher:", {k: teacher[k] for k in keys})
        print("  reply:  ", {k: reply.get(k) for k in keys})
        print("  teacher reasoning:", teacher["reasoning"])
        print("  reply reasoning:  ", str(reply.get("reasoning", log.raw_reply))[:300])
    print(f"{same} of {n} weights replies equal the frontier policy's logits")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
