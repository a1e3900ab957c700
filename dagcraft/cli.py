"""The ``dagcraft`` command line: a table of commands (:data:`COMMANDS`), each its arguments
and the typed function it calls. Argument parsing only; the work is in the modules called."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from dagcraft.yamlpos import ConfigError

log = logging.getLogger("dagcraft")


@dataclass(frozen=True)
class Command:
    """One ``dagcraft`` command (or subcommand): its name, help, arguments and what it runs;
    ``sub`` makes it a group (``dagcraft bench sim``)."""

    name: str
    help: str
    args: Callable[[argparse.ArgumentParser], None] = lambda p: None
    run: Callable[[argparse.Namespace], int] | None = None
    sub: tuple[Command, ...] = ()


def _world_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--world", type=Path, default=None,
                   help="world spec YAML (default: worlds/thesis.yaml)")  # fmt: skip


def _tensorboard_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tensorboard", type=Path, default=None, metavar="DIR",
                   help="also write the training statistics as TensorBoard event files to DIR")  # fmt: skip


def _json_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _print(result: dict, as_json: bool, *, table: bool = False) -> None:
    if as_json:
        print(json.dumps(result))
    elif table:
        for key, value in result.items():
            print(f"{key:28s} {value}")
    else:
        print(json.dumps(result, indent=2))


def _set_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="set",
                   help="override a config key (dotted, e.g. ppo.lr=1e-3); repeatable")  # fmt: skip


def _load_config(args: argparse.Namespace):
    """``args.config`` with ``--set`` overrides on top."""
    from dagcraft.config import load_config, parse_override

    return load_config(args.config, dict(parse_override(s) for s in getattr(args, "set", [])))


def _overrides(cfg, args):
    if getattr(args, "run_dir", None) is not None:
        cfg.run_dir = str(args.run_dir)
    if getattr(args, "seed", None) is not None:
        cfg.seed = args.seed
    return cfg


# ---- world, rendering ----------------------------------------------------------------------------
def _render_args(p: argparse.ArgumentParser, out: str = "episode.gif", full: bool = True) -> None:
    _world_arg(p)
    p.add_argument("--out", type=Path, default=Path(out))
    p.add_argument("--steps", type=int, default=300 if not full else 200)
    p.add_argument("--seed", type=int, default=0)
    if full:
        p.add_argument("--every", type=int, default=1, help="keep every N-th frame")
        p.add_argument("--policy", default="random", choices=["random"])


def _render(args: argparse.Namespace, demo: bool = False) -> int:
    from dagcraft.services.sim.render import render_episode
    from dagcraft.world import load_world

    spec = load_world(args.world)
    if demo:
        log.info("demo: a short random-action simulation of world '%s', rendered (no training; "
                 "`make run` trains)", spec.name)  # fmt: skip
        summary = render_episode(spec, args.out, steps=args.steps, seed=args.seed, every=2)
    else:
        summary = render_episode(spec, args.out, steps=args.steps, seed=args.seed,
                                 every=args.every, policy=args.policy)  # fmt: skip
    log.info("wrote %s (%d frames, %d steps, items at the end: %s)", summary["path"],
             summary["frames"], summary["steps"], ", ".join(summary["items"]) or "none")  # fmt: skip
    return 0


def _world(args: argparse.Namespace) -> int:
    from dagcraft.world import load_world

    print(json.dumps(describe_world(load_world(args.file)), indent=2))
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH (e.g. 48x40), got {text!r}") from None
    return w, h


def _generate_args(p: argparse.ArgumentParser) -> None:
    from dagcraft.worldgen import LIMITS, VOCABULARIES

    def lim(key: str) -> str:
        return f"{LIMITS[key][0]}..{LIMITS[key][1]}"

    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--agents", type=int, default=2, help=f"agents ({lim('agents')})")
    p.add_argument("--depth", type=int, default=4,
                   help=f"layers from the resources to the goal ({lim('depth')})")  # fmt: skip
    p.add_argument("--branches", type=int, default=2, help=f"items per layer ({lim('branches')})")
    p.add_argument("--traps", type=int, default=0,
                   help=f"subtasks that pay and lead nowhere the goal needs ({lim('traps')})")  # fmt: skip
    p.add_argument("--size", type=_size, default=None, metavar="WxH",
                   help=f"grid size ({lim('width')} each; default: drawn)")  # fmt: skip
    p.add_argument("--river", choices=["yes", "no"], default=None,
                   help="a river with a crossing to open (default: drawn, 2 in 3)")  # fmt: skip
    p.add_argument("--enemy", choices=["none", "static", "dynamic"], default="none")
    p.add_argument("--vocab", choices=sorted(VOCABULARIES), default="train",
                   help="the name vocabulary (train and heldout share no name)")  # fmt: skip
    p.add_argument("--name", default=None, help="the world's name (default: from the parameters)")
    p.add_argument("--out", type=Path, required=True, help="the YAML file to write")


def _generate(args: argparse.Namespace) -> int:
    from dagcraft.worldgen import GenParams, WorldGenError, generate_text

    width, height = args.size or (None, None)
    params = GenParams(seed=args.seed, agents=args.agents, depth=args.depth,
                       branches=args.branches, traps=args.traps, width=width, height=height,
                       river=None if args.river is None else args.river == "yes",
                       enemy=args.enemy, vocab=args.vocab, name=args.name)  # fmt: skip
    try:
        text = generate_text(params)
    except WorldGenError as exc:
        log.error("world generate: --%s", exc)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text, encoding="utf-8")
    from dagcraft.world import load_world

    spec = load_world(args.out)
    log.info("wrote %s: world %r, %d agents, %d items, %d subtasks (%d traps)", args.out, spec.name,
             spec.n_agents, len(spec.items), len(spec.subtasks),
             len(spec.subtasks) - len(spec.goal_relevant))  # fmt: skip
    return 0


def describe_world(spec) -> dict:
    return {
        "name": spec.name,
        "grid": [spec.width, spec.height],
        "agents": spec.n_agents,
        "items": list(spec.items),
        "topological_order": list(spec.topo_order),
        "options": [
            {
                "index": o.index,
                "name": o.name,
                "target": spec.targets[o.target].display if o.target >= 0 else None,
                "agents": list(o.agents),
                "requires": spec.names(o.requires_bits),
            }
            for o in spec.options
        ],
        "targets": [{"index": t.index, "name": t.name, "display": t.display} for t in spec.targets],
        "obs_dims": {
            "mixing": spec.obs_dim_mixing,
            "hrl": spec.obs_dim_hrl,
            "state": spec.state_dim,
        },
        "d_max": spec.d_max,
    }


# ---- training: in process, as services -----------------------------------------------------------
def _train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", type=Path, required=True, help="training config YAML (configs/*.yaml)"
    )
    p.add_argument(
        "--resume", action="store_true", help="continue from the run directory's checkpoint"
    )
    p.add_argument("--total-steps", type=int, default=None, help="override the env-step budget")
    p.add_argument("--run-dir", type=Path, default=None, help="override the run directory")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--deterministic", action="store_true",
                   help="every message through the codec, one torch thread: the stats equal "
                        "`dagcraft up --deterministic`'s update for update (slower)")  # fmt: skip
    p.add_argument("--record", action="store_true",
                   help="record every message to RUN_DIR/segment-NNN.mcap, as `dagcraft up` does")  # fmt: skip
    p.add_argument("--overlap", nargs="?", const="thread", default=False,
                   choices=["thread", "process"],
                   help="collect the next rollout during the update (policy lag 1, a core "
                        "each, as the services run): in a thread, or (`--overlap process`) "
                        "in a child process, free of the GIL; "
                        "figures in docs/benchmarks.md")  # fmt: skip
    _set_arg(p)
    _tensorboard_arg(p)


def _train(args: argparse.Namespace) -> int:
    from dagcraft.train import train
    from dagcraft.transport import RecordingSink
    from dagcraft.world import load_world

    cfg = _overrides(_load_config(args), args)
    if args.total_steps is not None:
        cfg.total_steps = args.total_steps
    sinks = []
    if args.record:
        run_dir = Path(cfg.run_dir or Path("runs") / cfg.name)
        sinks.append(RecordingSink(load_world(cfg.world), run_dir, cfg.name, skip=()))
    try:
        trainer = train(cfg, resume=args.resume, progress=not args.no_progress,
                        tensorboard=args.tensorboard, deterministic=args.deterministic,
                        sinks=sinks, overlap=args.overlap)  # fmt: skip
    finally:
        for sink in sinks:
            sink.close()
    from dagcraft.summary import summary_lines

    s = trainer.history[-1] if trainer.history else None
    if s is not None:
        log.info("final completion: %s", {k: round(v, 3) for k, v in s["completion"].items()})
    print("\n".join(["", *summary_lines(s, trainer.spec, trainer.run_dir, cfg.name)]), flush=True)
    return 0


#: ServiceConfig fields ``dagcraft up`` does not take: per-service (the launcher numbers the
#: sims), secret (the token travels by environment), or given its own meaning below.
_UP_EXCLUDE = ("worker", "token", "connect")


def _up_args(p: argparse.ArgumentParser) -> None:
    from dagcraft.service import LAUNCHER_BUS_MODES, add_arguments

    # auto: peer when the router is on this host (the embedded one, or --connect to loopback)
    add_arguments(p, exclude=_UP_EXCLUDE, defaults={"run_id": None, "bus_mode": "auto"},
                  choices={"bus_mode": LAUNCHER_BUS_MODES})  # fmt: skip
    p.add_argument("--connect", default=None,
                   help="join an external Zenoh router (tcp/HOST:PORT) instead of starting one")  # fmt: skip
    p.add_argument("--restart", choices=["no", "on-failure"], default="no",
                   help="restart crashed services")  # fmt: skip


def _up(args: argparse.Namespace) -> int:
    from dagcraft.config import load_config
    from dagcraft.launch import up
    from dagcraft.service import config_from_args

    train_cfg = load_config(args.config)  # validates the config before anything starts
    cfg = config_from_args(args, run_id=args.run_id or train_cfg.name, connect="tcp/127.0.0.1:7447")
    return up(cfg, connect=args.connect, restart=args.restart)


# ---- recordings ------------------------------------------------------------------------------------
def _dashboard_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="an indexed .mcap file (recover a crashed one first), "
                   "or a run folder: all its segments in order")  # fmt: skip
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=9180)
    p.add_argument("--speed", type=float, default=0.0,
                   help="replay at the recorded pace times this (0: load it all at once)")  # fmt: skip


def _dashboard(args: argparse.Namespace) -> int:
    from dagcraft.services.monitor.dashboard import serve_recording

    try:
        return serve_recording(args.file, host=args.host, port=args.port, speed=args.speed)
    except (ValueError, OSError) as exc:  # no file, not indexed, port taken
        log.error("dashboard: %s", exc)
        return 1


def _mcap_info(args: argparse.Namespace) -> int:
    from dagcraft.services.monitor.recorder import info

    print(json.dumps(info(args.file), indent=2))
    return 0


def _mcap_recover_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path)
    p.add_argument("--out", type=Path, default=None, help="default: FILE with .recovered.mcap")


def _mcap_recover(args: argparse.Namespace) -> int:
    from dagcraft.services.monitor.recorder import recover

    out = args.out or args.file.with_suffix(".recovered.mcap")
    print(json.dumps(recover(args.file, out) | {"out": str(out)}))
    return 0


def _replay_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="an indexed .mcap file (recover a crashed one first)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="time scale (2: twice as fast; 0: no waiting)")  # fmt: skip
    p.add_argument("--topics", nargs="+", default=None, metavar="K",
                   help="topic names (rollout, frame, ...) or key expressions to replay (default: all)")  # fmt: skip
    p.add_argument("--connect", default=None,
                   help="the Zenoh router (tcp/HOST:PORT) to replay onto (default: an embedded one)")  # fmt: skip
    p.add_argument("--run-id", default=None, help="rewrite the run chunk of every key to this id")
    p.add_argument("--render", type=Path, default=None, metavar="OUT.gif",
                   help="only render the recorded frames to a GIF (no bus)")  # fmt: skip
    p.add_argument("--env-id", type=int, default=None, help="--render: which env (default: first)")


def _replay(args: argparse.Namespace) -> int:
    from dagcraft.services.monitor.replay import render_frames, run_replay

    try:
        if args.render is not None:
            print(json.dumps(render_frames(args.file, args.render, env_id=args.env_id)))
            return 0
        print(json.dumps(run_replay(args.file, connect=args.connect, speed=args.speed,
                                    topics=args.topics, run_id=args.run_id)))  # fmt: skip
    except (ValueError, OSError) as exc:  # OSError: no file; ConnectionError: no router
        log.error("replay: %s", exc)
        return 1
    return 0


# ---- experiments and the report ----------------------------------------------------------------------
def _dir_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dir", type=Path, default=None, help="experiments folder (default: experiments/)"
    )


def _experiment_list_args(p: argparse.ArgumentParser) -> None:
    _dir_arg(p)
    _json_arg(p)


def _experiment_list(args: argparse.Namespace) -> int:
    from dagcraft import experiments

    rows = [{"name": e.name, "run": e.run, "seeds": e.seeds, "budget": e.budget, "needs": e.needs,
             "runnable": e.blocked is None, "description": e.description}
            for e in experiments.list_experiments(args.dir)]  # fmt: skip
    if args.json:
        print(json.dumps(rows))
        return 0
    for r in rows:
        state = "ready" if r["runnable"] else "blocked"
        print(f"{r['name']:30s} {r['run']:10s} {state:8s} seeds={r['seeds']} "
              f"budget={r['budget']} needs={','.join(r['needs']) or '-'}")  # fmt: skip
    return 0


def _experiment_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", help="experiment name (experiments/NAME.yaml) or a YAML path")
    p.add_argument("--seeds", default=None,
                   help="N: seeds 0..N-1; or a list, e.g. 1,2 (default: the file's)")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("runs/experiments"))
    p.add_argument("--budget", type=int, default=None, help="override the env-step budget")
    p.add_argument("--overwrite", action="store_true", help="replace existing seed folders")
    _dir_arg(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _experiment_run(args: argparse.Namespace) -> int:
    from dagcraft import experiments

    exp = experiments.find_experiment(args.name, args.dir)
    seeds = None
    if args.seeds:
        parts = [int(x) for x in str(args.seeds).split(",")]
        seeds = parts if "," in str(args.seeds) else list(range(parts[0]))
        if not seeds:
            log.error("--seeds %s runs no seed (N counts seeds 0..N-1; a list: 0,2)", args.seeds)
            return 2
    results = experiments.run_experiment(exp, seeds=seeds, out=args.out, overwrite=args.overwrite,
                                         progress=not args.no_progress, budget=args.budget)  # fmt: skip
    for r in results:
        print(json.dumps({"experiment": r.experiment, "seed": r.seed, "wall_s": round(r.wall_s, 1),
                          "env_steps": r.env_steps, "recordings": [str(p) for p in r.recordings]}))  # fmt: skip
    return 0


def _report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", type=Path, nargs="*", metavar="RUN_DIR",
                   help="seed folders, experiment folders or a folder of experiments")  # fmt: skip
    p.add_argument("--suite", type=Path, nargs="+", default=None, metavar="RESULT.json",
                   help="`dagcraft bench suite --out` results: the world-suite table and figure")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("runs/report"))
    p.add_argument("--title", default="dagcraft experiments report")


def _report(args: argparse.Namespace) -> int:
    from dagcraft.report import build_report

    try:
        path = build_report(args.runs, args.out, title=args.title, suites=args.suite)
    except ValueError as exc:
        log.error("report: %s", exc)
        return 1
    print(path)
    return 0


# ---- benchmarks (they print numbers) ---------------------------------------------------------------
def _bench_sim_args(p: argparse.ArgumentParser) -> None:
    _world_arg(p)
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--obs-mode", default="hrl", choices=["hrl", "mixing"])
    p.add_argument("--enemy-mode", default=None, choices=["dynamic", "static"])
    p.add_argument("--seed", type=int, default=0)
    _json_arg(p)


def _bench_sim(args: argparse.Namespace) -> int:
    from dagcraft.bench import bench_sim
    from dagcraft.world import load_world

    result = bench_sim(load_world(args.world), envs=args.envs, seconds=args.seconds,
                       obs_mode=args.obs_mode, enemy_mode=args.enemy_mode, seed=args.seed)  # fmt: skip
    _print(result, args.json, table=True)
    return 0


def _bench_train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--max-steps", type=int, default=10_000_000)
    p.add_argument("--seed", type=int, default=None, help="one seed (default: the config's)")
    p.add_argument("--seeds", type=int, default=None, help="run seeds 0..N-1 and summarize")
    p.add_argument("--eval-episodes", type=int, default=1000)
    p.add_argument("--mode", choices=["inprocess", "services"], default="inprocess",
                   help="services: in-process vs OS processes over Zenoh, side by side")  # fmt: skip
    p.add_argument("--sim-workers", type=int, default=1)
    p.add_argument("--bus-mode", choices=["auto", "client", "peer"], default="auto",  # service.LAUNCHER_BUS_MODES
                   help="services: through the router (client) or directly between them (peer; "
                        "auto, the default: peer, the router being on this host)")  # fmt: skip
    p.add_argument("--run-dir", type=Path, default=None)
    p.add_argument("--overlap", nargs="?", const="thread", default=False,
                   choices=["thread", "process"],
                   help="in process: collect the next rollout during the update (policy lag "
                        "1), in a thread or a child process")  # fmt: skip
    p.add_argument("--no-profile", action="store_true",
                   help="skip the learner-alone / sim-alone / FLOP / matmul-peak profile")  # fmt: skip
    p.add_argument("--record", action="store_true",
                   help="in process: record the messages (not rollouts, frames, policy weights) to "
                        "RUN_DIR/seedN/segment-NNN.mcap, for the dashboard and `dagcraft report`")  # fmt: skip
    _set_arg(p)
    _json_arg(p)


def _bench_train(args: argparse.Namespace) -> int:
    from dagcraft.bench import bench_services, bench_train, summarize_seeds

    base = _overrides(_load_config(args), args)
    if args.mode == "services" and args.set:
        log.error("--set works in process only: the services read --config themselves "
                  "(write the overrides into a config file)")  # fmt: skip
        return 2
    if args.mode == "services":
        result = bench_services(base, max_steps=args.max_steps, sim_workers=args.sim_workers,
                                config_path=str(args.config), bus_mode=args.bus_mode)  # fmt: skip
        _print(result, args.json)
        return 0
    runs = []
    for seed in list(range(args.seeds)) if args.seeds else [base.seed]:
        run_dir = Path(base.run_dir or f"runs/bench_{base.name}") / f"seed{seed}"
        cfg = dataclasses.replace(base, seed=seed, run_dir=str(run_dir))
        sinks = []
        if args.record:
            from dagcraft.transport import RecordingSink
            from dagcraft.world import load_world

            sinks.append(RecordingSink(load_world(cfg.world), run_dir, cfg.name))  # no rollouts
        try:
            runs.append(bench_train(cfg, max_steps=args.max_steps, eval_episodes=args.eval_episodes,
                                    overlap=args.overlap, profile=not args.no_profile,
                                    sinks=sinks))  # fmt: skip
        finally:
            for sink in sinks:
                sink.close()
        log.info("seed %d: %s", seed, {k: runs[-1].get(k) for k in
                 ("steps_to_goal90", "goal_eval_rate", "wall_s", "env_steps_per_s")})  # fmt: skip
    _print(
        runs[0] if len(runs) == 1 else {"runs": runs, "summary": summarize_seeds(runs)}, args.json
    )
    return 0


def _bench_suite_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True)
    p.add_argument(
        "--worlds", type=Path, default=None, help="a folder of world files (default: worlds/suite)"
    )
    p.add_argument(
        "--backend", default=None, help="override commander.backend (oracle, random, ...)"
    )
    p.add_argument("--max-steps", type=int, default=10_000_000)
    p.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 on every world")
    p.add_argument("--eval-episodes", type=int, default=200)
    p.add_argument("--run-dir", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None, help="also write the JSON result here")
    _set_arg(p)
    _json_arg(p)


def _bench_suite(args: argparse.Namespace) -> int:
    from dagcraft.bench import bench_suite, world_files

    cfg = _load_config(args)
    if args.backend is not None:
        cfg.commander.backend = args.backend
        cfg.validate()
    from dagcraft.world import suite_path

    folder = args.worlds or suite_path()
    result = bench_suite(cfg, world_files(folder), max_steps=args.max_steps,
                         eval_episodes=args.eval_episodes, seeds=args.seeds,
                         run_dir=str(args.run_dir) if args.run_dir else None)  # fmt: skip
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    _print(result, args.json)
    return 0


def _bench_commander_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=Path("configs/hrl_oracle.yaml"))
    p.add_argument("--backend", default="hf", help="oracle, hf, ollama or openai")
    p.add_argument("--model", default=None, help="the backend's model (default: its own)")
    p.add_argument("--adapter", default=None, help="hf: a PEFT adapter directory")
    p.add_argument("--reasoning-tokens", type=int, default=None)
    p.add_argument("--recording", default=None, help="an MCAP file of an HRL run to replay")
    p.add_argument("--requests", type=Path, default=Path("runs/bench_commander/requests.npz"),
                   help="request stream file (made by an oracle HRL run when missing)")  # fmt: skip
    p.add_argument("--max-steps", type=int, default=8_000_000)
    p.add_argument("--max-seconds", type=float, default=None, help="stop the replay after this")
    p.add_argument("--no-reflection", action="store_true")
    _json_arg(p)


def _bench_commander(args: argparse.Namespace) -> int:
    from dagcraft.bench import machine
    from dagcraft.bench_commander import (
        bench_commander,
        load_requests,
        record_requests,
        requests_from_recording,
    )
    from dagcraft.config import load_config
    from dagcraft.world import load_world

    cfg = load_config(args.config)
    cfg.commander.backend = args.backend
    for field in ("model", "adapter", "reasoning_tokens"):
        value = vars(args)[field]
        if value is not None:
            setattr(cfg.commander, field, value)
    if args.no_reflection:
        cfg.hrl.reflection = False
    cfg.validate()
    if args.recording:
        batches = requests_from_recording(args.recording, load_world(cfg.world))
        source: dict = {"recording": args.recording}
    else:
        if not args.requests.exists():
            log.info("recording the request stream of an HRL + oracle run to 90%% goal ...")
            record_requests(str(args.config), max_steps=args.max_steps, out=args.requests)
        batches, source = load_requests(args.requests)
    result = {**bench_commander(cfg, batches, max_seconds=args.max_seconds), "stream": source,
              "machine": machine()}  # fmt: skip
    _print(result, args.json, table=True)
    return 0


def _bench_soak_args(p: argparse.ArgumentParser) -> None:
    from dagcraft.soak import add_arguments

    add_arguments(p)
    _json_arg(p)


def _bench_soak(args: argparse.Namespace) -> int:
    from dagcraft.soak import run_from_args

    return run_from_args(args, json_out=args.json)


def _router_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--listen", default="tcp/127.0.0.1:7447",
                   help="tcp/HOST:PORT to listen on (tcp/0.0.0.0:7447 in a container; "
                        "default %(default)s)")  # fmt: skip
    g.add_argument("--config", type=Path, default=None,
                   help="a Zenoh router config file (JSON5), held to the network rule: "
                        "multicast scouting off, listen endpoints named")  # fmt: skip


def _router(args: argparse.Namespace) -> int:
    """A standalone Zenoh router (a Python session in router mode) until SIGINT/SIGTERM."""
    import signal
    import threading

    from dagcraft.bus import Router, load_config_file

    if args.config is not None:
        router = Router(config=load_config_file(args.config, modes=("router",)))
    else:
        router = Router(listen=args.listen)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"dagcraft router: listening on {router.endpoint}", flush=True)
    with router:
        stop.wait()
    print("dagcraft router: stopped", flush=True)
    return 0


def _health_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--service", required=True, help="service name (monitor, learner, sim-0, ...)")
    p.add_argument("--dir", default=None,
                   help="the services' health directory (default $DAGCRAFT_HEALTH_DIR)")  # fmt: skip
    p.add_argument("--max-age", type=float, default=10.0,
                   help="seconds a heartbeat stays fresh (default %(default)s)")  # fmt: skip


def _health(args: argparse.Namespace) -> int:
    import os

    from dagcraft import health

    directory = args.dir or os.environ.get(health.ENV)
    if not directory:
        print(f"dagcraft health: give --dir or set ${health.ENV}", file=sys.stderr)
        return 2
    ok, why = health.check(directory, args.service, max_age_s=args.max_age)
    print(why, file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1


def _bench_chaos_args(p: argparse.ArgumentParser) -> None:
    from dagcraft.chaos import add_arguments

    add_arguments(p)
    _json_arg(p)


def _bench_sweep_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("sweep", type=Path, help="a sweep file (configs/sweeps/*.yaml)")
    p.add_argument("--seeds", type=int, default=None, help="override the file's seeds")
    p.add_argument("--max-steps", type=int, default=None, help="override the file's max_steps")
    p.add_argument("--worlds", type=Path, nargs="+", default=None,
                   help="override the file's worlds (world files)")  # fmt: skip
    p.add_argument("--only", default=None,
                   help="comma-separated variant names to run (the first listed is the baseline)")  # fmt: skip
    p.add_argument("--run-dir", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None,
                   help="write the JSON result here (and each run as a line of OUT.jsonl as it ends)")  # fmt: skip
    _json_arg(p)


def _bench_sweep(args: argparse.Namespace) -> int:
    from dagcraft.bench import bench_sweep, load_sweep

    only = [n.strip() for n in args.only.split(",") if n.strip()] if args.only else None
    sweep = load_sweep(args.sweep, worlds=args.worlds, seeds=args.seeds,
                       max_steps=args.max_steps, only=only)  # fmt: skip
    lines = args.out.with_suffix(".jsonl") if args.out else None
    if lines is not None:
        lines.parent.mkdir(parents=True, exist_ok=True)
        lines.write_text("")

    def log_row(row: dict) -> None:
        log.info("%s on %s seed %d: 90%% goal %s, fresh-episode goal %s, %.0f s", row["variant"],
                 row["world"], row["seed"], row["steps_to_goal90"], row["goal_eval_rate"],
                 row["wall_s"])  # fmt: skip
        if lines is not None:
            with lines.open("a") as f:
                f.write(json.dumps(row) + "\n")

    result = bench_sweep(sweep, run_dir=str(args.run_dir) if args.run_dir else None,
                         log_rows=log_row)  # fmt: skip
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    if args.json:
        _print(result, True)
    else:
        print(f"{'variant':24s} {'runs':>4s} {'90% reached':>11s} {'mean steps to 90%':>18s} "
              f"{'vs first':>8s} {'fresh goal':>10s} {'wall s':>7s}")  # fmt: skip
        for v in result["variants"]:
            print(f"{v['variant']:24s} {v['runs']:4d} {v['goal90_reached']:11d} "
                  f"{v['score_steps_to_goal90']:18,d} {v['vs_first']:8.3f} "
                  f"{v['mean_goal_eval_rate'] if v['mean_goal_eval_rate'] is not None else '-':>10} "
                  f"{v['wall_s']:7.0f}")  # fmt: skip
    return 0


def _bench_chaos(args: argparse.Namespace) -> int:
    from dagcraft.chaos import run_from_args

    return run_from_args(args, json_out=args.json)


COMMANDS: tuple[Command, ...] = (
    Command("demo", "a short random-action simulation rendered to a GIF (no training)",
            lambda p: _render_args(p, "runs/demo/episode.gif", full=False),
            lambda a: _render(a, demo=True)),
    Command("render", "render an episode of the world to a GIF", _render_args, _render),
    Command("world", "world files: check one and print what it derives, or generate one", sub=(
        Command("show", "validate a world spec and print what it derives (the default)",
                lambda p: p.add_argument("file", type=Path, nargs="?", default=None), _world),
        Command("generate", "write a random cooperative world the validator accepts",
                _generate_args, _generate),
    )),
    Command("train", "train in one process (the role drivers on the local transport)",
            _train_args, _train),
    Command("up", "run the services (router, monitor, commander, learner, sims) as processes",
            _up_args, _up),
    Command("router", "a standalone Zenoh router (the project's safe config)",
            _router_args, _router),
    Command("health", "is a service alive? (its last heartbeat file; for healthchecks)",
            _health_args, _health),
    Command("dashboard", "the dashboard of a recording (an MCAP file or a run folder)", _dashboard_args, _dashboard),
    Command("mcap", "inspect or repair recordings", sub=(
        Command("info", "topics, message counts, time range",
                lambda p: p.add_argument("file", type=Path), _mcap_info),
        Command("recover", "salvage a file whose writer was killed into a valid indexed file",
                _mcap_recover_args, _mcap_recover),
    )),
    Command("replay", "re-publish a recording onto the bus, or render its frames to a GIF",
            _replay_args, _replay),
    Command("experiment", "the runs of the thesis's chapter 7 (experiments/*.yaml)", sub=(
        Command("list", "every experiment, its run mode, seeds, budget and needs",
                _experiment_list_args, _experiment_list),
        Command("run", "run one experiment, every seed recording an MCAP file",
                _experiment_run_args, _experiment_run),
    )),
    Command("report", "tables 8-10 and the figures of chapter 7 from MCAP recordings",
            _report_args, _report),
    Command("bench", "benchmarks (print numbers)", sub=(
        Command("sim", "simulator throughput with random actions", _bench_sim_args, _bench_sim),
        Command("train", "train to 90%% goal, then confirm on 1,000 fresh episodes",
                _bench_train_args, _bench_train),
        Command("suite", "a config on every world of a suite: first goal, 90%% goal, fresh episodes",
                _bench_suite_args, _bench_suite),
        Command("sweep", "a config's variants (dotted-key overrides) on several worlds and seeds",
                _bench_sweep_args, _bench_sweep),
        Command("commander", "LLM calls an HRL run needs (dedup + cache) and their latency",
                _bench_commander_args, _bench_commander),
        Command("soak", "the service stack for N minutes: memory per process, messages lost",
                _bench_soak_args, _bench_soak),
        Command("chaos", "services and the router SIGKILLed on a seeded schedule: what survives",
                _bench_chaos_args, _bench_chaos),
    )),
)  # fmt: skip


def _add(subparsers, cmd: Command, depth: int) -> None:
    p = subparsers.add_parser(cmd.name, help=cmd.help)
    cmd.args(p)
    if cmd.sub:
        sub = p.add_subparsers(dest=f"command_{depth}", required=True)
        for c in cmd.sub:
            _add(sub, c, depth + 1)
    else:
        p.set_defaults(handler=cmd.run)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole parser, or with ``only`` a command's own (the others' argument builders import
    what they describe, torch included: a healthcheck every few seconds must not pay for it)."""
    parser = argparse.ArgumentParser(prog="dagcraft", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for cmd in COMMANDS:
        if only is None or cmd.name == only:
            _add(sub, cmd, 1)
    if only is None or only == "finetune":
        from dagcraft.finetune.cli import add_parser as add_finetune  # `dagcraft finetune ...`

        add_finetune(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    i = next((j for j, a in enumerate(argv) if not a.startswith("-")), None)
    if i is not None and argv[i] == "world" and (len(argv) == i + 1 or argv[i + 1] not in
                                                 ("show", "generate", "-h", "--help")):  # fmt: skip
        argv.insert(i + 1, "show")  # `dagcraft world FILE` as before
    known = {c.name for c in COMMANDS} | {"finetune"}
    args = build_parser(argv[i] if i is not None and argv[i] in known else None).parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return args.handler(args)
    except ConfigError as exc:
        log.error("%s", exc)
        return 2


if __name__ == "__main__":
    sys.exit(main())
