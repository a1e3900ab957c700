"""The soak's accounting (dagcraft.soak.count): published vs recorded per reliable topic, on a
recording written here."""

from __future__ import annotations

from pathlib import Path

from dagcraft import topics
from dagcraft.proto import pb
from dagcraft.services.monitor.recorder import McapRecorder
from dagcraft.soak import count

RUN = "soak"
T0 = 1_735_689_600_000_000_000


def _hdr(sender: str, seq: int) -> pb.Header:
    return pb.Header(run_id=RUN, sender=sender, seq=seq, stamp_ns=T0 + seq)


def test_lost_messages_are_counted_per_sender_and_topic(tmp_path: Path) -> None:
    """The learner publishes 10 messages (seq 1-10: policy, stats alternating), 2 of them lost
    (seq 4 and 7: a stats and a policy); the sim's 6 rollouts are all recorded. Its last heartbeat
    says what each published."""
    lost = {4, 7}
    with McapRecorder(tmp_path / "segment-000.mcap", background_flush=False) as rec:
        for seq in range(1, 11):
            if seq in lost:
                continue
            if seq % 2:
                key, msg = topics.POLICY.key(RUN), pb.PolicyWeights(header=_hdr("learner", seq))
            else:
                key, msg = topics.STATS.key(RUN), pb.TrainingStats(header=_hdr("learner", seq))
            rec.write(key, msg.DESCRIPTOR.full_name, msg.SerializeToString(),
                      log_time_ns=T0 + seq * 1_000_000_000)  # fmt: skip
        for seq in range(1, 7):
            msg = pb.RolloutBatch(header=_hdr("sim-0", seq), worker=0)
            rec.write(topics.ROLLOUT.key(RUN, worker=0), msg.DESCRIPTOR.full_name,
                      msg.SerializeToString(), log_time_ns=T0 + seq)  # fmt: skip
        for service, counters in (
            ("learner", {"published_policy": 5, "published_stats": 5}),
            ("sim-0", {"published_rollout": 6}),
        ):
            hb = pb.Heartbeat(service=service, pid=1, counters=counters)
            rec.write(topics.HEARTBEAT.key(RUN, service=service), hb.DESCRIPTOR.full_name,
                      hb.SerializeToString(), log_time_ns=T0 + 20_000_000_000)  # fmt: skip

    counts = count(tmp_path)
    assert counts["learner/policy"] == {"published": 5, "recorded": 4, "lost": 1, "extra": 0}
    assert counts["learner/stats"] == {"published": 5, "recorded": 4, "lost": 1, "extra": 0}
    assert counts["sim-0/rollout"] == {"published": 6, "recorded": 6, "lost": 0, "extra": 0}
