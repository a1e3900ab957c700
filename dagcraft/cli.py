"""The ``dagcraft`` command line: argument parsing only; each command calls a typed function."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

from dagcraft.yamlpos import ConfigError

log = logging.getLogger("dagcraft")


def _world_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--world", type=Path, default=None, help="world spec YAML (default: worlds/thesis.yaml)"
    )


def _tensorboard_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tensorboard", type=Path, default=None, metavar="DIR",
                   help="also write the training statistics as TensorBoard event files to DIR")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dagcraft", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "demo", help="the main job for now: a short random-action simulation rendered to a GIF"
    )
    _world_arg(p)
    p.add_argument("--out", type=Path, default=Path("runs/demo/episode.gif"))
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)

    p = sub.add_parser("render", help="render an episode of the world to a GIF")
    _world_arg(p)
    p.add_argument("--out", type=Path, default=Path("episode.gif"))
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--every", type=int, default=1, help="keep every N-th frame")
    p.add_argument("--policy", default="random", choices=["random"])

    p = sub.add_parser("world", help="validate a world spec and print what it derives")
    p.add_argument("file", type=Path, nargs="?", default=None)

    p = sub.add_parser(
        "train", help="train in one process (sim, commander and learner wired directly)"
    )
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
    _tensorboard_arg(p)

    p = sub.add_parser(
        "up", help="run the services (router, monitor, commander, learner, sims) as processes"
    )
    p.add_argument("--config", type=Path, default=Path("configs/hrl_oracle.yaml"))
    p.add_argument("--sim-workers", type=int, default=1, help="shard the envs over N sim processes")
    p.add_argument(
        "--connect",
        default=None,
        help="join an external Zenoh router (tcp/HOST:PORT) instead of starting one",
    )
    p.add_argument(
        "--zenoh-config", default=None, metavar="PATH",
        help="open every bus from a Zenoh config file, {service} = sim/learner/commander/monitor/"
        "launcher (multi-host: deploy/zenoh/secure/client-{service}.json5; default "
        "$DAGCRAFT_ZENOH_CONFIG)",
    )  # fmt: skip
    p.add_argument("--run-id", default=None, help="run id (default: the config's name)")
    p.add_argument("--run-dir", type=Path, default=None)
    p.add_argument("--total-steps", type=int, default=None)
    p.add_argument("--max-policy-lag", type=int, default=1)
    p.add_argument("--commander-timeout-s", type=float, default=30.0)
    p.add_argument(
        "--resume", action="store_true", help="the learner continues from its checkpoint"
    )
    p.add_argument(
        "--restart", choices=["no", "on-failure"], default="no", help="restart crashed services"
    )
    p.add_argument("--metrics-host", default="127.0.0.1",
                   help="address of the /metrics servers and the dashboard")  # fmt: skip
    p.add_argument("--metrics-port", type=int, default=None,
                   help="first of the services' /metrics ports (monitor P, commander P+1, learner "
                        "P+2, sim-i P+3+i; default 9100; 0: free ports; negative: none)")  # fmt: skip
    p.add_argument("--dashboard-port", type=int, default=None,
                   help="the monitor's dashboard (default 9180; negative: none)")  # fmt: skip
    p.add_argument("--deterministic", action="store_true",
                   help="sims on-policy, each report answered before the next step, one torch "
                        "thread: the stats equal `dagcraft train --deterministic`'s (slower)")  # fmt: skip
    _tensorboard_arg(p)

    p = sub.add_parser("dashboard", help="the dashboard of a recording (an MCAP file)")
    p.add_argument("file", type=Path, help="an indexed .mcap file (recover a crashed one first)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=9180)
    p.add_argument("--speed", type=float, default=0.0,
                   help="replay at the recorded pace times this (0: load it all at once)")  # fmt: skip

    p = sub.add_parser("mcap", help="inspect or repair recordings")
    msub = p.add_subparsers(dest="mcap", required=True)
    q = msub.add_parser("info", help="topics, message counts, time range")
    q.add_argument("file", type=Path)
    q = msub.add_parser(
        "recover", help="salvage a file whose writer was killed into a valid indexed file"
    )
    q.add_argument("file", type=Path)
    q.add_argument("--out", type=Path, default=None, help="default: FILE with .recovered.mcap")

    p = sub.add_parser(
        "replay", help="re-publish a recording onto the bus, or render its frames to a GIF"
    )
    p.add_argument("file", type=Path, help="an indexed .mcap file (recover a crashed one first)")
    p.add_argument(
        "--speed", type=float, default=1.0, help="time scale (2: twice as fast; 0: no waiting)"
    )
    p.add_argument(
        "--topics", nargs="+", default=None, metavar="K",
        help="topic names (rollout, frame, ...) or key expressions to replay (default: all)",
    )  # fmt: skip
    p.add_argument(
        "--connect", default=None,
        help="the Zenoh router (tcp/HOST:PORT) to replay onto (default: an embedded one)",
    )  # fmt: skip
    p.add_argument("--run-id", default=None, help="rewrite the run chunk of every key to this id")
    p.add_argument("--render", type=Path, default=None, metavar="OUT.gif",
                   help="only render the recorded frames to a GIF (no bus)")  # fmt: skip
    p.add_argument("--env-id", type=int, default=None, help="--render: which env (default: first)")

    p = sub.add_parser("experiment", help="the runs of the thesis's chapter 7 (experiments/*.yaml)")
    esub = p.add_subparsers(dest="experiment", required=True)
    q = esub.add_parser("list", help="every experiment, its run mode, seeds, budget and needs")
    q.add_argument(
        "--dir", type=Path, default=None, help="experiments folder (default: experiments/)"
    )
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q = esub.add_parser("run", help="run one experiment, every seed recording an MCAP file")
    q.add_argument("name", help="experiment name (experiments/NAME.yaml) or a YAML path")
    q.add_argument(
        "--seeds", default=None, help="N: seeds 0..N-1; or a list, e.g. 1,2 (default: the file's)"
    )
    q.add_argument("--out", type=Path, default=Path("runs/experiments"))
    q.add_argument("--budget", type=int, default=None, help="override the env-step budget")
    q.add_argument("--overwrite", action="store_true", help="replace existing seed folders")
    q.add_argument(
        "--dir", type=Path, default=None, help="experiments folder (default: experiments/)"
    )
    q.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = sub.add_parser(
        "report", help="tables 8-10 and the figures of chapter 7 from MCAP recordings"
    )
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN_DIR",
                   help="seed folders, experiment folders or a folder of experiments")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("runs/report"))
    p.add_argument("--title", default="dagcraft experiments report")

    bench = sub.add_parser("bench", help="benchmarks (print numbers)")
    bsub = bench.add_subparsers(dest="bench", required=True)
    p = bsub.add_parser("sim", help="simulator throughput with random actions")
    _world_arg(p)
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--obs-mode", default="hrl", choices=["hrl", "mixing"])
    p.add_argument("--enemy-mode", default=None, choices=["dynamic", "static"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p = bsub.add_parser("train", help="train to 90%% gold, then confirm on 1,000 fresh episodes")
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--max-steps", type=int, default=10_000_000)
    p.add_argument("--seed", type=int, default=None, help="one seed (default: the config's)")
    p.add_argument("--seeds", type=int, default=None, help="run seeds 0..N-1 and summarize")
    p.add_argument("--eval-episodes", type=int, default=1000)
    p.add_argument(
        "--mode",
        choices=["inprocess", "services"],
        default="inprocess",
        help="services: in-process vs OS processes over Zenoh, side by side",
    )
    p.add_argument("--sim-workers", type=int, default=1)
    p.add_argument("--run-dir", type=Path, default=None)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p = bsub.add_parser(
        "commander", help="LLM calls an HRL run needs (dedup + cache) and their latency"
    )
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
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p = bsub.add_parser(
        "soak", help="the service stack for N minutes: memory per process, messages lost"
    )
    from dagcraft.soak import add_arguments as add_soak_arguments

    add_soak_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    from dagcraft.finetune.cli import add_parser as add_finetune  # `dagcraft finetune ...`

    add_finetune(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return _dispatch(args)
    except ConfigError as exc:
        log.error("%s", exc)
        return 2


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "finetune":
        return args.handler(args)
    from dagcraft.world import load_world

    if args.command in ("demo", "render"):
        from dagcraft.services.sim.render import render_episode

        spec = load_world(args.world)
        if args.command == "demo":
            log.info(
                "demo: until training with all services lands, `make run` runs a short "
                "random-action simulation of world '%s' and renders it",
                spec.name,
            )
            summary = render_episode(spec, args.out, steps=args.steps, seed=args.seed, every=2)
        else:
            summary = render_episode(
                spec,
                args.out,
                steps=args.steps,
                seed=args.seed,
                every=args.every,
                policy=args.policy,
            )
        log.info("wrote %s (%d frames, %d steps, items at the end: %s)", summary["path"],
                 summary["frames"], summary["steps"], ", ".join(summary["items"]) or "none")  # fmt: skip
        return 0

    if args.command == "world":
        spec = load_world(args.file)
        print(json.dumps(describe_world(spec), indent=2))
        return 0

    if args.command == "up":
        from dagcraft.config import load_config
        from dagcraft.launch import up
        from dagcraft.service import ServiceConfig

        train_cfg = load_config(args.config)  # validates the config before anything starts
        name = train_cfg.name
        cfg = ServiceConfig(
            config=str(args.config), run_id=args.run_id or name, sim_workers=args.sim_workers,
            run_dir=str(args.run_dir) if args.run_dir else None, total_steps=args.total_steps,
            max_policy_lag=args.max_policy_lag, commander_timeout_s=args.commander_timeout_s,
            resume=args.resume,
        )  # fmt: skip
        cfg = dataclasses.replace(
            cfg, metrics_host=args.metrics_host, metrics_port=args.metrics_port,
            dashboard_port=args.dashboard_port,
            tensorboard=str(args.tensorboard) if args.tensorboard else None,
            zenoh_config=args.zenoh_config, deterministic=args.deterministic,
        )  # fmt: skip
        return up(cfg, connect=args.connect, restart=args.restart)

    if args.command == "dashboard":
        from dagcraft.services.monitor.dashboard import serve_recording

        try:
            return serve_recording(args.file, host=args.host, port=args.port, speed=args.speed)
        except (ValueError, OSError) as exc:  # no file, not indexed, port taken
            log.error("dashboard: %s", exc)
            return 1

    if args.command == "mcap":
        from dagcraft.services.monitor.recorder import info, recover

        if args.mcap == "info":
            print(json.dumps(info(args.file), indent=2))
            return 0
        out = args.out or args.file.with_suffix(".recovered.mcap")
        print(json.dumps(recover(args.file, out) | {"out": str(out)}))
        return 0

    if args.command == "replay":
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

    if args.command == "train":
        from dagcraft.config import load_config
        from dagcraft.train import train

        cfg = _overrides(load_config(args.config), args)
        if args.total_steps is not None:
            cfg.total_steps = args.total_steps
        sinks = []
        if args.record:
            from dagcraft.transport import RecordingSink

            run_dir = Path(cfg.run_dir or Path("runs") / cfg.name)
            sinks.append(RecordingSink(load_world(cfg.world), run_dir, cfg.name, skip=()))
        try:
            trainer = train(cfg, resume=args.resume, progress=not args.no_progress,
                            tensorboard=args.tensorboard, deterministic=args.deterministic,
                            sinks=sinks)  # fmt: skip
        finally:
            for sink in sinks:
                sink.close()
        s = trainer.history[-1] if trainer.history else None
        log.info("done: %d updates, %d env steps, %.0f s; checkpoint %s", trainer.learner.updates,
                 trainer.learner_driver.env_steps, trainer.wall_s, trainer.checkpoint_path)  # fmt: skip
        if s is not None:
            log.info("final completion: %s", {k: round(v, 3) for k, v in s["completion"].items()})
        return 0

    if args.command == "experiment":
        from dagcraft import experiments

        if args.experiment == "list":
            exps = experiments.list_experiments(args.dir)
            rows = [{"name": e.name, "run": e.run, "seeds": e.seeds, "budget": e.budget,
                     "needs": e.needs, "runnable": e.blocked is None, "description": e.description}
                    for e in exps]  # fmt: skip
            if args.json:
                print(json.dumps(rows))
            else:
                for r in rows:
                    state = "ready" if r["runnable"] else "blocked"
                    print(f"{r['name']:30s} {r['run']:10s} {state:8s} seeds={r['seeds']} "
                          f"budget={r['budget']} needs={','.join(r['needs']) or '-'}")  # fmt: skip
            return 0
        exp = experiments.find_experiment(args.name, args.dir)
        seeds = None
        if args.seeds:
            parts = [int(x) for x in str(args.seeds).split(",")]
            seeds = parts if "," in str(args.seeds) else list(range(parts[0]))
            if not seeds:
                log.error(
                    "--seeds %s runs no seed (N counts seeds 0..N-1; a list: 0,2)", args.seeds
                )
                return 2
        results = experiments.run_experiment(exp, seeds=seeds, out=args.out, overwrite=args.overwrite,
                                             progress=not args.no_progress, budget=args.budget)  # fmt: skip
        for r in results:
            print(json.dumps({"experiment": r.experiment, "seed": r.seed, "wall_s": round(r.wall_s, 1),
                              "env_steps": r.env_steps, "recordings": [str(p) for p in r.recordings]}))  # fmt: skip
        return 0

    if args.command == "report":
        from dagcraft.report import build_report

        try:
            path = build_report(args.runs, args.out, title=args.title)
        except ValueError as exc:
            log.error("report: %s", exc)
            return 1
        print(path)
        return 0

    if args.command == "bench" and args.bench == "train":
        from dagcraft.bench import bench_train, summarize_seeds
        from dagcraft.config import load_config

        base = _overrides(load_config(args.config), args)
        if args.mode == "services":
            from dagcraft.bench import bench_services

            result = bench_services(base, max_steps=args.max_steps, sim_workers=args.sim_workers,
                                    config_path=str(args.config))  # fmt: skip
            print(json.dumps(result) if args.json else json.dumps(result, indent=2))
            return 0
        seeds = list(range(args.seeds)) if args.seeds else [base.seed]
        runs = []
        for seed in seeds:
            cfg = dataclasses.replace(
                base,
                seed=seed,
                run_dir=str(Path(base.run_dir or f"runs/bench_{base.name}") / f"seed{seed}"),
            )
            runs.append(
                bench_train(cfg, max_steps=args.max_steps, eval_episodes=args.eval_episodes)
            )
            log.info(
                "seed %d: %s",
                seed,
                {
                    k: runs[-1].get(k)
                    for k in ("steps_to_gold90", "gold_eval_rate", "wall_s", "env_steps_per_s")
                },
            )
        result = runs[0] if len(runs) == 1 else {"runs": runs, "summary": summarize_seeds(runs)}
        print(json.dumps(result) if args.json else json.dumps(result, indent=2))
        return 0

    if args.command == "bench" and args.bench == "commander":
        return _bench_commander(args)

    if args.command == "bench" and args.bench == "soak":
        from dagcraft.soak import run_from_args

        return run_from_args(args, json_out=args.json)

    if args.command == "bench" and args.bench == "sim":
        from dagcraft.bench import bench_sim

        spec = load_world(args.world)
        result = bench_sim(
            spec,
            envs=args.envs,
            seconds=args.seconds,
            obs_mode=args.obs_mode,
            enemy_mode=args.enemy_mode,
            seed=args.seed,
        )
        if args.json:
            print(json.dumps(result))
        else:
            for key, value in result.items():
                print(f"{key:28s} {value}")
        return 0
    raise AssertionError(f"unhandled command {args.command}")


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
        if getattr(args, field) is not None:
            setattr(cfg.commander, field, getattr(args, field))
    if args.no_reflection:
        cfg.hrl.reflection = False
    cfg.validate()
    source: dict = {}
    if args.recording:
        batches = requests_from_recording(args.recording, load_world(cfg.world))
        source = {"recording": args.recording}
    else:
        if not args.requests.exists():
            log.info("recording the request stream of an HRL + oracle run to 90%% Gold ...")
            record_requests(str(args.config), max_steps=args.max_steps, out=args.requests)
        batches, source = load_requests(args.requests)
    result = {**bench_commander(cfg, batches, max_seconds=args.max_seconds), "stream": source,
              "machine": machine()}  # fmt: skip
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:28s} {value}")
    return 0


def _overrides(cfg, args):
    if getattr(args, "run_dir", None) is not None:
        cfg.run_dir = str(args.run_dir)
    if getattr(args, "seed", None) is not None:
        cfg.seed = args.seed
    return cfg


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


if __name__ == "__main__":
    sys.exit(main())
