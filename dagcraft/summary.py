"""The few lines a newcomer reads at the end of a run (``make run``, ``dagcraft up``,
``dagcraft train``): how far it got, how fast, where the recording is, how to look at it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from dagcraft.world import WorldSpec


def _at(v) -> str:
    return "not yet" if v is None else f"at {v / 1e6:.2f}M env steps"


def last_stats(run_dir: Path) -> dict | None:
    path = Path(run_dir) / "stats.jsonl"
    if not path.exists():
        return None
    lines = path.read_text().splitlines()
    return json.loads(lines[-1]) if lines else None


def summary_lines(stats: dict | None, spec: WorldSpec, run_dir: Path, name: str,
                  dashboard_port: int = 9180) -> list[str]:  # fmt: skip
    """The end-of-run summary of the last update's ``stats`` (None: no update ran)."""
    run_dir = Path(run_dir)
    if stats is None:
        return [f"Run {name}: no update was made (see the log above)."]
    goal = spec.goal_subtasks[0] if spec.goal_subtasks else "goal"
    wall = stats.get("wall_s") or 0.0
    rate = stats["env_steps"] / wall if wall else 0.0
    lines = [
        f"Run {name} finished: {stats['update']} updates, {stats['env_steps'] / 1e6:.2f}M env steps "
        f"in {wall:.0f} s ({rate / 1e3:.1f}k env-steps/s).",
        f"  goal ({goal}): first reached {_at(stats.get('first_goal'))}, by 90% of episodes "
        f"{_at(stats.get('steps_to_goal90'))}; {stats['goal_success_rate']:.1%} of the last "
        f"{min(stats['episodes'], 1000)} episodes.",
    ]
    segments = sorted(run_dir.glob("segment-*.mcap"))
    exe = Path(sys.executable).parent / "dagcraft"
    cmd = str(exe) if exe.exists() else "dagcraft"
    if segments:
        seg = segments[-1]
        whole = seg if len(segments) == 1 else run_dir  # a run folder: every segment in order
        lines += [f"  recording:  {seg}" + (f" (+{len(segments) - 1} earlier)" if len(segments) > 1 else ""),
                  f"  look at it: {cmd} dashboard {whole}   (then http://127.0.0.1:{dashboard_port}/)"]  # fmt: skip
    lines.append(
        f"  stats:      {run_dir / 'stats.jsonl'}; checkpoint: {run_dir / 'checkpoint.pt'}"
    )
    return lines
