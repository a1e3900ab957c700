"""``dagcraft finetune dataset|train|eval|export``: argument parsing only; each command calls a
typed function of ``dagcraft.finetune``. Registered by ``dagcraft/cli.py`` via
:func:`add_parser`; ``python -m dagcraft.finetune.cli`` runs it standalone."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("dagcraft.finetune")

WEIGHTS_PROMPTS = ("dag", "report")
"""A weights example's prompt: the DAG's system turn then the report, or the report alone."""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``finetune`` command (and its subcommands) to a ``dagcraft`` subparsers object."""
    from dagcraft.finetune.dataset import DAG_CHECKS, DatasetConfig
    from dagcraft.finetune.multiworld import KINDS, STATE_MODES, THESIS_MODES, WorldsConfig

    p = subparsers.add_parser("finetune", help="the commander's LoRA/QLoRA fine-tuning (6.9)")
    p.set_defaults(handler=run)
    fsub = p.add_subparsers(dest="finetune", required=True)

    q = fsub.add_parser("dataset", help="build the oracle-labelled ChatML dataset (JSONL)")
    q.add_argument("--world", type=Path, default=None, help="world spec (default: thesis)")
    q.add_argument("--out", type=Path, default=Path("data"), help="output folder")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--n", type=int, default=1200, help="examples before split/duplication")
    q.add_argument("--dag-check", choices=DAG_CHECKS,
                   default=DatasetConfig.dag_check, help="the replies' reasoning style (docs/finetune.md)")  # fmt: skip
    w = q.add_argument_group("across worlds (docs/finetune.md, Across worlds)")
    w.add_argument("--generate", type=int, default=None, metavar="N",
                   help="N generated training worlds (train vocabulary); held-out ones too")  # fmt: skip
    w.add_argument("--worlds", type=Path, default=None, metavar="DIR",
                   help="a folder of world files used as training worlds")  # fmt: skip
    w.add_argument("--heldout", type=int, default=WorldsConfig.heldout, metavar="M",
                   help="generated held-out worlds (heldout vocabulary and seeds)")  # fmt: skip
    w.add_argument("--heldout-worlds", type=Path, default=None, metavar="DIR",
                   help="a folder of world files used as held-out worlds")  # fmt: skip
    w.add_argument("--thesis", choices=THESIS_MODES, default=WorldsConfig.thesis,
                   help="the thesis world: held out (default), a training world, or left out")  # fmt: skip
    w.add_argument("--states-per-world", type=int, default=WorldsConfig.states_per_world,
                   help="states per world and query kind (a sample above it: --states)")  # fmt: skip
    w.add_argument("--states", choices=STATE_MODES, default=WorldsConfig.states,
                   help="how a world's sample of options examples is drawn: phase (stratified "
                        "by phase) or balanced (half so, half evening out each subtask's "
                        "ready/blocked verdicts)")  # fmt: skip
    w.add_argument("--kinds", default=",".join(KINDS),
                   help="query kinds: options (HRL), weights (the Mixing Board)")  # fmt: skip
    w.add_argument("--weights-prompt", choices=WEIGHTS_PROMPTS, default="dag",
                   help="weights examples: dag (the DAG's system turn, then the report: the "
                        "commander's weights_dag: true) or report (the report alone)")  # fmt: skip
    w.add_argument("--weights-check", action="store_true",
                   help="weights replies start with the facts checklist (the commander's "
                        "weights_check: true)")  # fmt: skip
    w.add_argument("--weights-check-status", action="store_true",
                   help="with --weights-check: each target's verdict follows its facts (the "
                        "commander's weights_check_status: true)")  # fmt: skip

    q = fsub.add_parser("train", help="LoRA/QLoRA SFT with TRL from a preset YAML")
    q.add_argument("--config", required=True,
                   help="finetune/configs/<preset>.yaml or a preset name (tiny, smollm2-cpu, ...)")  # fmt: skip
    q.add_argument("--output-dir", default=None, help="override the config's output_dir")
    q.add_argument("--max-steps", type=int, default=None, help="override max_steps")
    q.add_argument("--no-progress", action="store_true", help="log lines instead of a bar")

    q = fsub.add_parser("eval", help="exact-match, eval loss, token accuracy: base vs adapter")
    q.add_argument("--adapter", type=Path, default=None, help="adapter folder (train's output)")
    q.add_argument("--base", default=None,
                   help="base model (default: the adapter's; smollm2, tiny or a path)")  # fmt: skip
    q.add_argument("--data", type=Path, default=None,
                   help="dataset folder with val.jsonl (default: the adapter's)")  # fmt: skip
    q.add_argument("--worlds", type=Path, default=None, metavar="DIR",
                   help="score the examples of every world file in DIR (both query kinds)")  # fmt: skip
    q.add_argument("--per-world", type=int, default=None, metavar="N",
                   help="N examples per world, seeded and stratified by kind and phase")  # fmt: skip
    q.add_argument("--seed", type=int, default=0, help="seed of the worlds' examples and samples")
    q.add_argument("--weights-prompt", choices=WEIGHTS_PROMPTS, default=None,
                   help="with --worlds: the weights examples' prompt (as finetune dataset; "
                        "default: the adapter's data's)")  # fmt: skip
    q.add_argument("--json", action="store_true",
                   help="print one JSON object last: exact match overall and per world")  # fmt: skip
    q.add_argument("--text-tokens", type=int, default=None,
                   help="constrained free-text budget per reasoning key (default 160; across "
                        "worlds 320)")  # fmt: skip
    q.add_argument("--max-new-tokens", type=int, default=None,
                   help="greedy reply budget (default 320 for assignments, 256 for weights)")  # fmt: skip
    q.add_argument("--limit", type=int, default=None, help="first N validation examples")
    q.add_argument("--per-phase", type=int, default=None,
                   help="first K validation examples of each phase (a CPU-sized subset)")  # fmt: skip
    q.add_argument("--base-report", type=Path, default=None,
                   help="reuse the base model's scores from an earlier eval JSON (same examples)")  # fmt: skip
    q.add_argument("--modes", default="constrained,greedy",
                   help="comma list of decoding modes: constrained, greedy, feasible "
                        "(constrained to the DAG's options, the commander's constrain: feasible), "
                        "scaffold (constrained, the reasoning written as the data's checklists: "
                        "the commander's scaffold: named|plan|walk), scripted (the labellers' own replies: no model)")  # fmt: skip
    q.add_argument("--scaffold-needs", choices=("choose", "copy"), default="choose",
                   help="scaffold mode: each need's count chosen (default) or copied from the "
                        "item's own line (the commander's scaffold_needs)")  # fmt: skip
    q.add_argument("--no-base", action="store_true", help="skip the base model")
    q.add_argument("--out", type=Path, default=None, help="JSON report (default: beside adapter)")
    q.add_argument("--threads", type=int, default=None, help="torch threads")

    q = fsub.add_parser("export", help="merge the adapter into its base; write an Ollama Modelfile")
    q.add_argument("--adapter", type=Path, required=True)
    q.add_argument("--out", type=Path, required=True)
    q.add_argument("--base", default=None, help="base model (default: the adapter's)")
    q.add_argument("--dtype", choices=["float32", "bfloat16", "float16"], default="float32",
                   help="weights of the merged model (bfloat16 halves the size)")  # fmt: skip
    return p


def run(args: argparse.Namespace) -> int:
    if args.finetune == "dataset":
        from dagcraft.finetune.dataset import DatasetConfig, make_dataset

        if args.generate is not None or args.worlds is not None:
            return _world_dataset(args)
        report = make_dataset(
            args.world, args.out, DatasetConfig(n=args.n, seed=args.seed, dag_check=args.dag_check)
        )
        print(json.dumps(report, indent=2))
        log.info("wrote %s/train.jsonl (%d), val.jsonl (%d), stats.json", args.out,
                 report["train"]["examples"], report["val"]["examples"])  # fmt: skip
        return 0

    if args.finetune == "train":
        from dagcraft.finetune.config import load_config
        from dagcraft.finetune.train import train

        cfg = load_config(args.config)
        if args.output_dir:
            cfg.output_dir = args.output_dir
        if args.max_steps is not None:
            cfg.max_steps = args.max_steps
        out = train(cfg, progress=not args.no_progress)
        print(json.dumps({k: v for k, v in out.items() if k != "config"}, indent=2))
        return 0

    if args.finetune == "eval":
        from dagcraft.finetune.evaluate import evaluate, print_table

        modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
        scripted_only = set(modes) == {"scripted"}
        if args.adapter is None and args.base is None and args.worlds is None and not scripted_only:
            log.error("eval: give --adapter, --base, or both (or --worlds)")
            return 2
        report = evaluate(
            adapter=args.adapter, base=args.base, data=args.data, limit=args.limit,
            modes=modes, include_base=not args.no_base, out=args.out, threads=args.threads,
            per_phase=args.per_phase, base_report=args.base_report, worlds=args.worlds,
            per_world=args.per_world, seed=args.seed, text_tokens=args.text_tokens,
            max_new_tokens=args.max_new_tokens,
            weights_dag=None if args.weights_prompt is None else args.weights_prompt == "dag",
            scaffold_needs=args.scaffold_needs,
        )  # fmt: skip
        print_table(report)
        if args.json:
            from dagcraft.finetune.evaluate import json_summary

            print(json.dumps(json_summary(report)))
        return 0

    if args.finetune == "export":
        from dagcraft.finetune.export import export

        print(
            json.dumps(export(args.adapter, args.out, base=args.base, dtype=args.dtype), indent=2)
        )
        return 0
    raise AssertionError(args.finetune)


def _world_dataset(args: argparse.Namespace) -> int:
    from dagcraft.finetune.multiworld import WorldsConfig, make_world_dataset

    cfg = WorldsConfig(
        generate=args.generate or 0, heldout=args.heldout,
        worlds=str(args.worlds) if args.worlds else None,
        heldout_worlds=str(args.heldout_worlds) if args.heldout_worlds else None,
        thesis=args.thesis, states_per_world=args.states_per_world, states=args.states,
        kinds=[k.strip() for k in args.kinds.split(",") if k.strip()], seed=args.seed,
        dag_check=args.dag_check, weights_dag=args.weights_prompt == "dag",
        weights_check=args.weights_check, weights_check_status=args.weights_check_status,
    )  # fmt: skip
    try:
        report = make_world_dataset(args.out, cfg)
    except ValueError as exc:  # a bad setting or a leaking split: say so, no traceback
        log.error("dataset: %s", exc)
        return 2
    print(json.dumps({k: v for k, v in report.items() if k != "worlds"}, indent=2))
    log.info("wrote %s/train.jsonl (%d, %d worlds), val.jsonl (%d, %d held-out worlds) in %.1f s",
             args.out, report["train"]["examples"], report["split"]["train_worlds"],
             report["val"]["examples"], report["split"]["heldout_worlds"], report["build_s"])  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    from dagcraft.yamlpos import ConfigError

    parser = argparse.ArgumentParser(prog="dagcraft")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        return run(args)
    except ConfigError as exc:
        log.error("%s", exc)
        return 2


if __name__ == "__main__":
    sys.exit(main())
