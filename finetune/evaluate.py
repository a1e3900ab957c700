"""Evaluation of a commander model on the held-out examples (thesis 6.9.4): the base model and
the adapter side by side.

Per model and held-out example:

- **eval loss and mean token accuracy** on the assistant reply only (teacher forcing; the same
  quantities TRL logs: cross-entropy over the reply tokens and the share of reply tokens whose
  argmax prediction is right);
- **exact match**: the reply is parsed by the commander's own parser
  (``replies.parse_assignment``, which also rejects DAG-infeasible options) and the options are
  compared with the oracle's label, in up to three decoding modes:
  ``greedy`` = plain ``generate()`` (what the thesis measured: a reply that does not parse is a
  miss), ``constrained`` = the commander's ``ConstrainedDecoder`` (always valid JSON naming
  real options: what the hf backend does at run time) and ``feasible`` = the same decoder with
  the option choices limited to what the DAG allows for the inventory (the backend's
  ``constrain: feasible``; a reply that ``constrained`` gets right is right here too).

Results are split by phase, by whether the prompt had the synthetic failure prior (the
"reflection prefix"), by SOA, and by whether the inventory appears in the training set at all.

Cost: SmolLM2 prompts are ~650 tokens, ~5 s a forward pass on the shared 2 cores. The system
prompt is the same for every example, so its KV cache is computed once per model and copied for
each example's loss and greedy passes (the constrained decoder reads its prompt itself).
"""

from __future__ import annotations

import copy
import json
import logging
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

from dagcraft.finetune.dataset import read_jsonl
from dagcraft.finetune.train import ADAPTER_META, resolve_base
from dagcraft.services.commander import prompts
from dagcraft.services.commander.replies import ReplyError, parse_assignment
from dagcraft.world import WorldSpec, load_world

log = logging.getLogger("dagcraft.finetune")

MODES = ("constrained", "greedy", "feasible")


def adapter_meta(adapter: str | Path | None) -> dict:
    """What ``train`` wrote beside the adapter (base model, config, figures); {} if absent."""
    if adapter is None:
        return {}
    p = Path(adapter) / ADAPTER_META
    return json.loads(p.read_text(encoding="utf-8")) if p.exists() else {}


def default_data_dir(meta: dict) -> Path | None:
    cfg = meta.get("config") or {}
    if cfg.get("dataset_dir"):
        return Path(cfg["dataset_dir"])
    if cfg.get("output_dir") or cfg.get("name"):
        return Path(cfg.get("output_dir") or Path("runs") / "finetune" / cfg["name"]) / "data"
    return None


TEXT_TOKENS = 160
"""Free-text budget per reasoning key, as the adapter experiments' ``reasoning_tokens``: the
longest checklist (the ``named`` style, an SOA-corrupted inventory) is ~140 SmolLM2 tokens."""


def reply_segments(spec: WorldSpec, *, reflection: bool, text_tokens: int = TEXT_TOKENS,
                   bits: int | None = None):  # fmt: skip
    """The constrained template of a reply, exactly the hf backend's
    (``llm.assignment_format`` + ``llm.constrained_segments``): the dataset's keys in its order,
    free text for reasoning keys, a choice of option names (with ``bits``: only the options the
    DAG allows for that inventory, the commander's ``constrain: feasible``)."""
    from dagcraft.services.commander.llm import assignment_format, constrained_segments

    fmt = assignment_format(spec, reflection=reflection, bits=bits)
    return constrained_segments(fmt, text_tokens)


class _Scorer:
    """One model's passes over the examples, sharing the system prompt's KV cache."""

    def __init__(self, model, tok, spec: WorldSpec):
        import torch

        self.torch, self.model, self.tok, self.spec = torch, model, tok, spec
        self.eos = [i for i in {tok.eos_token_id, tok.convert_tokens_to_ids("<|im_end|>")}
                    if isinstance(i, int) and i >= 0]  # fmt: skip
        sys_msgs = [{"role": "system", "content": prompts.system_prompt(spec)}]
        self.prefix = self._ids(self.tok.apply_chat_template(sys_msgs, tokenize=True))
        with torch.no_grad():
            self.prefix_cache = model(
                input_ids=torch.tensor([self.prefix]), use_cache=True
            ).past_key_values
        self._decoder = None

    @staticmethod
    def _ids(out) -> list[int]:
        if isinstance(out, dict) or hasattr(out, "input_ids"):
            out = out["input_ids"]
        return list(out)

    def _split(self, ids: list[int]):
        """(cache copy, the ids after the cached prefix) or (None, ids) if it is no prefix."""
        n = len(self.prefix)
        if ids[:n] == self.prefix and len(ids) > n:
            return copy.deepcopy(self.prefix_cache), ids[n:]
        return None, ids

    def loss(self, messages: list[dict]) -> tuple[float, int, int]:
        """(summed cross-entropy, correct argmax tokens, reply tokens) over the reply turn."""
        torch = self.torch
        prompt = self._ids(self.tok.apply_chat_template(messages[:-1], tokenize=True,
                                                        add_generation_prompt=True))  # fmt: skip
        full = self._ids(self.tok.apply_chat_template(messages, tokenize=True))
        if full[: len(prompt)] != prompt:
            raise ValueError("the chat template does not extend the prompt with the reply")
        cache, rest = self._split(full)
        start = len(prompt) - (len(full) - len(rest))  # first reply token, within `rest`
        with torch.no_grad():
            logits = self.model(
                input_ids=torch.tensor([rest]), past_key_values=cache, use_cache=cache is not None
            ).logits[0]
        target = torch.tensor(rest[start:])
        pred_logits = logits[start - 1 : len(rest) - 1].float()
        ce = torch.nn.functional.cross_entropy(pred_logits, target, reduction="sum")
        correct = int((pred_logits.argmax(-1) == target).sum())
        return float(ce), correct, len(target)

    def greedy(self, messages: list[dict], max_new_tokens: int = 240) -> str:
        torch = self.torch
        ids = self._ids(self.tok.apply_chat_template(messages[:-1], tokenize=True,
                                                     add_generation_prompt=True))  # fmt: skip
        cache, _ = self._split(ids)
        with torch.no_grad():
            out = self.model.generate(
                input_ids=torch.tensor([ids]), attention_mask=torch.ones(1, len(ids), dtype=torch.long),
                past_key_values=cache, max_new_tokens=max_new_tokens, do_sample=False,
                eos_token_id=self.eos, pad_token_id=self.tok.pad_token_id or self.eos[0],
            )  # fmt: skip
        return self.tok.decode(out[0, len(ids) :], skip_special_tokens=True)

    def constrained(self, messages: list[dict], reflection: bool, bits: int | None = None) -> str:
        from dagcraft.services.commander.hf import ConstrainedDecoder

        if self._decoder is None:
            self._decoder = ConstrainedDecoder(self.model, self.tok)
        segs = reply_segments(self.spec, reflection=reflection, bits=bits)
        return self._decoder.render(messages[:-1], segs)


OUTCOMES = ("match", "wrong", "infeasible", "unparseable")


def outcome(spec: WorldSpec, text: str, meta: dict) -> str:
    """'match' (the oracle's options), 'wrong' (valid and feasible, not the oracle's),
    'infeasible' (valid option names the DAG rejects for this inventory) or 'unparseable'."""
    try:
        parsed = parse_assignment(text, spec, int(meta["bits"]))
    except ReplyError:
        return "infeasible" if _names_ok(spec, text) else "unparseable"
    return "match" if list(parsed.options) == list(meta["label"]) else "wrong"


REASONING_KEYS = (prompts.DAG_CHECK, prompts.REFLECTION)


def reasoning_match(text: str, reference: str) -> dict[str, bool]:
    """For each reasoning key of the dataset's reply (``dag_check``, ``reflection``): whether
    the model's reply has exactly that text. Not part of exact match (the options are), but it
    says whether the reasoning is the one trained (a wrong diagnosis can precede right options)."""
    from dagcraft.services.commander.replies import extract_json

    try:
        want = extract_json(reference)
    except ReplyError:  # a hand-edited dataset line: nothing to compare with
        return {}
    try:
        got = extract_json(text)
    except ReplyError:
        got = {}
    return {k: str(got.get(k, "")).strip() == str(want[k]).strip()
            for k in REASONING_KEYS if k in want}  # fmt: skip


def _names_ok(spec: WorldSpec, text: str) -> bool:
    """Whether ``text`` is JSON naming a real option for every agent (feasible or not)."""
    from dagcraft.services.commander.replies import extract_json

    try:
        obj = extract_json(text)
    except ReplyError:
        return False
    names = {o.name.upper() for o in spec.options}
    for a in range(spec.n_agents):
        v = obj.get(prompts.option_key(a))
        if not isinstance(v, str) or v.strip().strip("\"'").upper().replace(" ", "_") not in names:
            return False
    return True


def summarize(rows: Sequence[dict], modes: Sequence[str], train_bits: set[int]) -> dict:
    """Exact-match rates per split and outcome counts per mode, from scored rows."""
    exact: dict[str, dict] = {}
    outcomes: dict[str, dict] = {}
    reasoning: dict[str, dict] = {}
    for mode in modes:
        groups: dict[str, list[bool]] = defaultdict(list)
        for r in rows:
            hit = r[mode]["outcome"] == "match"
            for k in (
                "all", f"phase {r['phase']}",
                "with reflection prefix" if r["prior"] else "without reflection prefix",
                "soa" if r["soa"] else "no soa",
                "inventory seen in train" if r["bits"] in train_bits else "inventory unseen in train",
            ):  # fmt: skip
                groups[k].append(hit)
        exact[mode] = {
            k: {"n": len(v), "exact_match": round(sum(v) / len(v), 4)}
            for k, v in sorted(groups.items(), key=lambda kv: (kv[0] != "all", kv[0]))
        }
        outcomes[mode] = {o: sum(r[mode]["outcome"] == o for r in rows) for o in OUTCOMES}
        hits: dict[str, list[bool]] = defaultdict(list)
        for r in rows:
            for k, ok in r[mode].get("reasoning", {}).items():
                hits[k].append(ok)
        reasoning[mode] = {k: {"n": len(v), "match": sum(v)} for k, v in hits.items()}
    return {"exact_match": exact, "outcomes": outcomes, "reasoning": reasoning}


def score_model(model, tok, spec: WorldSpec, records: Sequence[dict], train_bits: set[int],
                modes: Sequence[str], label: str = "") -> dict:  # fmt: skip
    """Every metric for one model over ``records`` (dataset lines with their meta)."""
    from tqdm import tqdm

    scorer = _Scorer(model, tok, spec)
    ce_sum = correct = tokens = 0.0
    rows = []
    t0 = time.perf_counter()
    for rec in tqdm(records, desc=f"eval {label}".strip(), leave=False):
        meta, msgs = rec["meta"], rec["messages"]
        ce, ok_tok, n_tok = scorer.loss(msgs)
        ce_sum, correct, tokens = ce_sum + ce, correct + ok_tok, tokens + n_tok
        row = {"bits": meta["bits"], "phase": meta["phase"], "label": meta["label"],
               "prior": meta["prior"], "soa": meta["soa"], "loss": ce / max(n_tok, 1)}  # fmt: skip
        for mode in modes:
            if mode == "greedy":
                text = scorer.greedy(msgs)
            else:  # constrained (any option name) or feasible (only the DAG's options)
                bits = meta["bits"] if mode == "feasible" else None
                text = scorer.constrained(msgs, bool(meta["reflection_prompt"]), bits)
            row[mode] = {"reply": text, "outcome": outcome(spec, text, meta),
                         "reasoning": reasoning_match(text, msgs[-1]["content"])}  # fmt: skip
        rows.append(row)
    return {
        "n": len(records),
        "eval_loss": round(ce_sum / max(tokens, 1), 5),
        "mean_token_accuracy": round(correct / max(tokens, 1), 5),
        **summarize(rows, modes, train_bits),
        "wall_s": round(time.perf_counter() - t0, 1),
        "examples": rows,
    }


def select(records: list[dict], *, limit: int | None = None,
           per_phase: int | None = None) -> list[dict]:  # fmt: skip
    """The first ``per_phase`` examples of every phase (file order), then the first ``limit``:
    a CPU-sized subset that still covers each phase."""
    if per_phase:
        seen: dict[int, int] = defaultdict(int)
        kept = []
        for r in records:
            p = r["meta"]["phase"]
            if seen[p] < per_phase:
                seen[p] += 1
                kept.append(r)
        records = kept
    return records[:limit] if limit else records


def evaluate(*, adapter: str | Path | None = None, base: str | None = None,
             data: str | Path | None = None, limit: int | None = None,
             modes: Sequence[str] = MODES, include_base: bool = True,
             out: str | Path | None = None, threads: int | None = None,
             per_phase: int | None = None,
             base_report: str | Path | None = None) -> dict:  # fmt: skip
    """Score the base model and/or the adapter on ``val.jsonl`` (or a per-phase subset); write
    and return the report. ``base_report`` reuses the base model's scores from an earlier run."""
    import torch

    from dagcraft.services.commander.hf import load_model

    for m in modes:
        if m not in MODES:
            raise ValueError(f"unknown decoding mode {m!r} (allowed: {', '.join(MODES)})")
    if threads:
        torch.set_num_threads(threads)
    meta = adapter_meta(adapter)
    base = base or meta.get("base_model") or "smollm2"
    cfg = meta.get("config") or {}
    data_dir = Path(data) if data else default_data_dir(meta)
    if data_dir is None or not (data_dir / "val.jsonl").exists():
        raise FileNotFoundError(f"no val.jsonl under {data_dir}: pass --data")
    spec = load_world(cfg.get("world"))
    records = select(read_jsonl(data_dir / "val.jsonl"), limit=limit, per_phase=per_phase)
    train_bits = {r["meta"]["bits"] for r in read_jsonl(data_dir / "train.jsonl")} if (
        data_dir / "train.jsonl").exists() else set()  # fmt: skip
    path = resolve_base(base)
    report: dict = {"base_model": base, "adapter": str(adapter) if adapter else None,
                    "data": str(data_dir), "n": len(records), "modes": list(modes), "models": {}}  # fmt: skip
    runs = ([("base", None)] if include_base or adapter is None else []) + (
        [("adapter", adapter)] if adapter else []
    )
    if base_report:  # the base model's scores from an earlier run on the same examples
        prev = json.loads(Path(base_report).read_text(encoding="utf-8"))
        if [r["bits"] for r in prev["models"]["base"]["examples"]] != [
            r["meta"]["bits"] for r in records
        ]:
            raise ValueError(f"{base_report} was computed on other examples")
        base_res = prev["models"]["base"]
        for r, rec in zip(base_res["examples"], records, strict=True):
            for mode in modes:
                r[mode]["outcome"] = outcome(spec, r[mode]["reply"], rec["meta"])
                r[mode]["reasoning"] = reasoning_match(
                    r[mode]["reply"], rec["messages"][-1]["content"]
                )
        base_res.update(summarize(base_res["examples"], modes, train_bits))
        base_res.pop("invalid_replies", None)
        report["models"]["base"] = base_res
        runs = [r for r in runs if r[0] != "base"]
    for name, ad in runs:
        model, tok = load_model(path, adapter=str(ad) if ad else None)
        log.info("eval %s (%s%s) on %d examples", name, base, f" + {ad}" if ad else "",
                 len(records))  # fmt: skip
        report["models"][name] = score_model(model, tok, spec, records, train_bits, modes, name)
        del model
    target = Path(out) if out else (Path(adapter) if adapter else data_dir) / "eval.json"
    target.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    report["written_to"] = str(target)
    return report


def table(report: dict) -> str:
    """Base and adapter side by side: losses, token accuracy, exact match per split and mode."""
    names = list(report["models"])
    res = report["models"]
    lines = [f"{'metric':<56}" + "".join(f"{n:>12}" for n in names)]

    def row(label: str, values: list) -> None:
        lines.append(f"{label:<56}" + "".join(f"{v:>12}" for v in values))

    row("eval loss (reply tokens)", [f"{res[n]['eval_loss']:.4f}" for n in names])
    row("mean token accuracy", [f"{res[n]['mean_token_accuracy']:.2%}" for n in names])
    for mode in report["modes"]:
        for o in OUTCOMES[1:]:
            row(f"{o} replies ({mode})", [res[n]["outcomes"][mode][o] for n in names])
        for k in REASONING_KEYS:
            got = [res[n].get("reasoning", {}).get(mode, {}).get(k) for n in names]
            if any(got):
                row(f"{k} text = the dataset's ({mode})",
                    [f"{g['match']}/{g['n']}" if g else "-" for g in got])  # fmt: skip
        keys = list(res[names[0]]["exact_match"][mode])
        for k in keys:
            cells = []
            for n in names:
                g = res[n]["exact_match"][mode].get(k)
                cells.append(f"{g['exact_match']:.1%}" if g else "-")
            n_k = res[names[0]]["exact_match"][mode][k]["n"]
            row(f"exact match {mode}: {k} (n={n_k})", cells)
    return "\n".join(lines)


def print_table(report: dict) -> None:
    print(table(report))
    if report.get("written_to"):
        print(f"report: {report['written_to']}")
