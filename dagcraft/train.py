"""In-process training (``dagcraft train``): the three role drivers (sim, commander, learner) on
one :class:`~dagcraft.transport.LocalTransport`, stepped in turn. The services run the very
same drivers over Zenoh (``dagcraft up``); only the transport and the loop around them differ.

One update: the sim collects a rollout (its requests answered by the commander as they are
made) and publishes it; the learner updates and publishes the policy and the stats; the
commander (Mixing runs) turns the stats into the weights the sim applies at the next rollout.
``deterministic=True`` sends every message through the codec (what Zenoh would deliver) and
uses one torch thread, so the run equals ``dagcraft up --deterministic`` update for update.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dagcraft.config import TrainConfig
from dagcraft.proto import pb
from dagcraft.services.commander.driver import CommanderDriver
from dagcraft.services.learner.driver import LearnerDriver
from dagcraft.services.sim.driver import SimDriver
from dagcraft.simproc import SimProcess
from dagcraft.transport import LocalTransport, RecordingSink
from dagcraft.wiring import connect
from dagcraft.world import WorldSpec, load_world

log = logging.getLogger("dagcraft.train")

ROLES = ("monitor", "commander", "learner", "sim-0")


@dataclasses.dataclass
class Trainer:
    """An in-process run: its drivers on one local transport."""

    cfg: TrainConfig
    spec: WorldSpec
    transport: LocalTransport
    sim: SimDriver
    learner_driver: LearnerDriver
    commander_driver: CommanderDriver
    overlap: bool = False
    """Collect rollout k+1 (in a thread, with the policy in hand) while the learner updates on
    rollout k: policy lag 1, as the services run, each role on its own core. Off (the default:
    measured faster on a 2-core host where the update dominates, docs/benchmarks.md): strictly
    in turn, a run that is a function of its seed; ``--deterministic`` implies it."""
    process: SimProcess | None = None
    """``overlap="process"``: the sim and its commander in a child process (dagcraft/simproc.py),
    connected to this transport by a pipe; ``sim`` and ``commander_driver`` are then local
    copies on a transport of their own (evaluation and the benchmark's profile use them)."""
    _collecting: threading.Thread | None = dataclasses.field(default=None, repr=False)
    _collect_error: list = dataclasses.field(default_factory=list, repr=False)

    # what the run's parts are, for callers that look inside
    @property
    def learner(self):
        return self.learner_driver.learner

    @property
    def worker(self):
        return self.sim.worker

    @property
    def commander(self):
        return self.commander_driver.commander

    @property
    def board(self):
        return self.commander_driver.board

    @property
    def tracker(self):
        return self.learner_driver.tracker

    @property
    def history(self) -> collections.deque[dict]:
        """Every update's stats, in order (in process the history is not bounded)."""
        return self.learner_driver.history

    @property
    def run_dir(self) -> Path:
        return self.learner_driver.run_dir

    @property
    def checkpoint_path(self) -> Path:
        return self.learner_driver.checkpoint_path

    @property
    def wall_s(self) -> float:
        return self.learner_driver.wall_s

    def step(self) -> dict[str, Any]:
        """One update: the sim's rollout, then the learner's update on it (with ``overlap``:
        the update on the rollout collected during the previous update, while the sim
        collects the next; with ``process``, the child collects the next)."""
        if self.process is not None:
            self.process.check()
            stats = self.learner_driver.step(self.process.failed, block=True)
            self.process.check()
            assert stats is not None, "the learner had no rollout to train on"
            return stats
        if not self.overlap:
            self.sim.step()
            stats = self.learner_driver.step(block=False)
            assert stats is not None, "the learner had no rollout to train on"
            return stats
        if self._collecting is None:
            self.sim.step()  # the first rollout, before any update
        else:
            self._join()
        self._collecting = threading.Thread(target=self._collect, name="sim-0", daemon=True)
        self._collecting.start()
        stats = self.learner_driver.step(block=False)
        assert stats is not None, "the learner had no rollout to train on"
        return stats

    def _collect(self) -> None:
        try:
            self.sim.step()
        except BaseException as exc:  # re-raised in the caller's thread by _join
            self._collect_error.append(exc)

    def _join(self) -> None:
        if self._collecting is not None:
            self._collecting.join()
        if self._collect_error:
            raise self._collect_error.pop()

    def finish_collecting(self) -> None:
        """Wait for the rollout in collection (an overlapped run's last one is not trained
        on; its env steps are the sim's, not the learner's). A sim process is stopped, and the
        local sim given the final policy and the child's counters."""
        if self.process is not None:
            self.process.close()
            self.sim.worker.load_policy(self.learner.actor.state_dict(), self.learner.version)
            # the run's counters are the child's: the local copies report them
            final = self.process.final
            self.sim.worker.controller.counters.update(final.get("controller", {}))
            self.sim.counters.update(final.get("sim", {}))
            if "commander" in final:
                self.commander_driver.load_state_dict(final["commander"])
            if self.board is not None:
                self.sim.worker.set_weights(np.asarray(self.board.weights))
            return
        self._join()
        self._collecting = None

    def save(self) -> Path:
        return self.learner_driver.save()

    def extra_state(self) -> dict:
        """What the in-process checkpoint holds besides the learner's part (an overlapped
        run's rollout in collection is finished first: the envs are not saved mid-step; that
        rollout is then not trained on after a resume; a sim process's envs are not saved, as
        in a services run)."""
        if self.process is not None:
            return {}
        self._join()
        return {"sims": {0: self.sim.state_dict()}, "commander": self.commander_driver.state_dict()}

    def restore(self, state: dict) -> None:
        """The sims' envs and the commander from a checkpoint (a services checkpoint has only
        the learner's part: the envs then start afresh, as they do with a sim process)."""
        if self.process is not None:
            return
        if "sims" in state:
            self.sim.load_state_dict(state["sims"][0])
        if "commander" in state:
            self.commander_driver.load_state_dict(state["commander"])


def build_trainer(cfg: TrainConfig, spec: WorldSpec | None = None, *, sinks=(),
                  deterministic: bool = False, tensorboard: str | Path | None = None,
                  resume: bool = False, backend=None,
                  overlap: bool | str = False) -> Trainer:  # fmt: skip
    """Wire the drivers on a local transport and start the learner (from the run's checkpoint
    when ``resume``). ``sinks`` see every message (recordings, taps); ``backend`` replaces the
    configured commander backend (tests); ``overlap`` (not with ``deterministic``): True or
    "thread", or "process" (the sim in a child process): see :class:`Trainer`; the two roles
    then share ``ppo.torch_threads`` (one each on 2)."""
    cfg.validate()
    if overlap not in (False, True, "thread", "process"):
        raise ValueError(f"overlap must be False, 'thread' or 'process', not {overlap!r}")
    spec = spec or load_world(cfg.world)
    in_child = overlap == "process" and not deterministic
    overlap = bool(overlap) and not deterministic and not in_child
    if in_child and backend is not None:
        raise ValueError("overlap='process' builds its commander in the child from the "
                         "config: a backend object cannot be passed")  # fmt: skip
    # the child's interpreter starts (~1 s of imports) while the rest is built here
    process = SimProcess(cfg) if in_child else None
    try:
        threads = 1 if deterministic else cfg.ppo.torch_threads
        torch.set_num_threads(max(1, threads // 2) if overlap or in_child else threads)
        run_dir = Path(cfg.run_dir or Path("runs") / cfg.name)
        transport = LocalTransport(spec, cfg.name, roundtrip=deterministic, sinks=list(sinks))
        # with a sim process, the local sim and commander are on a transport of their own
        local = LocalTransport(spec, cfg.name) if in_child else transport
        sim = SimDriver(spec, cfg, local, max_policy_lag=0)
        commander = CommanderDriver(spec, cfg, local, backend=backend, inline=True)
        learner = LearnerDriver(spec, cfg, transport, run_dir=run_dir, tensorboard=tensorboard)
        if process is not None:
            connect(transport, learner=learner)
            connect(local, sims=[sim], commander=commander)
            process.attach(transport)  # before the learner publishes its first policy
        else:
            connect(transport, sims=[sim], learner=learner, commander=commander)
        trainer = Trainer(cfg, spec, transport, sim, learner, commander, overlap=overlap,
                          process=process)  # fmt: skip
        learner.extra_state = trainer.extra_state
        state = learner.start(resume=resume)
        if state is not None:
            trainer.restore(state)
    except BaseException:  # a child started for nothing is stopped
        if process is not None:
            process.close(timeout_s=5)
        raise
    return trainer


def train(
    cfg: TrainConfig,
    *,
    resume: bool = False,
    progress: bool = True,
    max_updates: int | None = None,
    callback: Callable[[Trainer, dict], bool | None] | None = None,
    tensorboard: str | Path | None = None,
    sinks=(),
    deterministic: bool = False,
    overlap: bool | str = False,
) -> Trainer:
    """Train until the run is over (``cfg.total_steps`` env steps or ``stop_at_goal_rate``),
    ``max_updates``, or the callback returns True. Writes ``stats.jsonl`` and the checkpoint
    under the run directory; ``sinks`` (e.g. a :class:`RecordingSink`) see every message."""
    trainer = build_trainer(cfg, sinks=sinks, deterministic=deterministic, tensorboard=tensorboard,
                            resume=resume, overlap=overlap)  # fmt: skip
    learner = trainer.learner_driver
    _heartbeats(trainer, pb.Heartbeat.STATE_RUNNING)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.total_steps, initial=learner.env_steps, unit="step", unit_scale=True,
                   dynamic_ncols=True, leave=False)  # fmt: skip
    done_updates = 0
    try:
        while not learner.done:
            before = learner.env_steps
            s = trainer.step()
            done_updates += 1
            if bar is not None:
                bar.update(learner.env_steps - before)
            if callback is not None and callback(trainer, s):
                break
            if max_updates is not None and done_updates >= max_updates:
                break
    finally:
        if bar is not None:
            bar.close()
        trainer.finish_collecting()
        learner.finish()
        _heartbeats(trainer, pb.Heartbeat.STATE_STOPPING)
        trainer.commander_driver.close()  # an LLM backend persists its cache
    return trainer


def _heartbeats(trainer: Trainer, state: int) -> None:
    """A heartbeat per role into each recording at the start and the end (the services'
    recordings have them; the recording sink stands for the monitor)."""
    from dagcraft import topics
    from dagcraft.codec import header

    counters = {"monitor": {}, "commander": trainer.commander_driver.counters,
                "learner": trainer.learner_driver.counters, "sim-0": trainer.sim.counters}  # fmt: skip
    for sink in trainer.transport.sinks:
        if not isinstance(sink, RecordingSink):
            continue
        for role in ROLES:
            msg = pb.Heartbeat(header=header(sink.run_id, role), service=role, state=state,
                               counters={k: int(v) for k, v in counters[role].items()})  # fmt: skip
            sink.write(topics.HEARTBEAT.key(sink.run_id, service=role), msg)


def evaluate(trainer: Trainer, episodes: int = 1000, seed: int = 12345) -> dict[str, Any]:
    """Freeze the policy and run ``episodes`` fresh episodes, one per env, so that short
    (successful) episodes are not over-counted; returns the goal rate and per-subtask completion."""
    cfg = dataclasses.replace(trainer.cfg, num_envs=episodes, seed=seed)
    spec = trainer.spec
    transport = LocalTransport(spec)
    sim = SimDriver(spec, cfg, transport, max_policy_lag=0)
    sim.worker.load_policy(trainer.learner.actor.state_dict(), trainer.learner.version)
    if trainer.commander is not None:  # a commander of its own: the run's counters stay the run's
        commander = CommanderDriver(
            spec, cfg, transport, backend=trainer.commander.backend, inline=True
        )
        connect(transport, sims=[sim], commander=commander)
    if trainer.board is not None:  # the Mixing Board's current weights pick the goals
        sim.worker.set_weights(np.asarray(trainer.board.weights))
    first = np.full(episodes, -1, np.int64)
    while (first < 0).any():
        ro = sim.worker.collect(num_steps=64)
        # episodes are listed in (step, env) order of completion
        order = np.concatenate([np.flatnonzero(ro.dones[t]) for t in range(ro.num_steps)])
        for env, bits in zip(order, ro.episodes["final_bits"], strict=True):
            if first[env] < 0:
                first[env] = bits
    goal = trainer.tracker.goal_bit
    rates = {
        s.name: float(((first >> spec.item_index[s.produces]) & 1).mean()) for s in spec.subtasks
    }
    return {
        "episodes": episodes,
        "goal_rate": float(((first & goal) == goal).mean()),
        "completion": rates,
    }


def run_summary(trainer: Trainer, wall_s: float | None = None) -> dict[str, Any]:
    """The headline numbers of a finished run (what ``dagcraft train`` prints at the end)."""
    tr, spec = trainer.tracker, trainer.spec
    goal = spec.goal_subtasks[0] if spec.goal_subtasks else None
    wall = trainer.wall_s if wall_s is None else wall_s
    return {
        "updates": trainer.learner.updates,
        "env_steps": trainer.learner_driver.env_steps,
        "goal": goal,
        "steps_to_first_goal": tr.first_reach.get(goal) if goal else None,
        "steps_to_goal90": tr.steps_to_goal90,
        "wall_s": round(wall, 1),
        "env_steps_per_s": round(trainer.learner_driver.env_steps / wall) if wall > 0 else None,
    }
