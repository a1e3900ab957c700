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
  ``constrain: feasible``; a reply that ``constrained`` gets right is right here too), and
  ``scaffold`` = ``constrained`` with the reasoning fields written as the data's checklists
  (the names from the world, every count, status and logit the model's: ``commander.scaffold``).

Results are split by phase, by whether the prompt had the synthetic failure prior (the
"reflection prefix"), by SOA, and by whether the inventory appears in the training set at all.

**Across worlds** (``--worlds DIR``, or a dataset made by ``finetune dataset --generate``):
the examples of each world (both query kinds: option assignments and the Mixing Board's
weights, drawn by ``finetune/multiworld.py`` from the world file alone, so any valid world
works), optionally ``--per-world N`` of them per world (seeded, stratified over kind and
phase), split by what their ``meta`` says: world, kind, K (agents), depth (the phase), traps
or none, reflection prompt or not, seen or unseen world (when the adapter's training worlds
are known). A weights reply is parsed by the board's ``parse_weights_reply``; it matches when
the board would apply the same weights as for the label (clip, softmax budget, guardrails).
The ``scripted`` mode is the labellers themselves answering each prompt (the oracle from the
prompt's inventory, the frontier policy from the report): the policy a model learnt from.

Cost: SmolLM2 prompts are ~650 tokens, ~5 s a forward pass on the shared 2 cores. The system
prompt is the same for every example, so its KV cache is computed once per model and copied for
each example's loss and greedy passes (the constrained decoder reads its prompt itself).
"""

from __future__ import annotations

import copy
import json
import logging
import random
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path

from dagcraft.finetune.dataset import read_jsonl
from dagcraft.finetune.train import ADAPTER_META, resolve_base
from dagcraft.services.commander import prompts
from dagcraft.services.commander.replies import ReplyError, parse_assignment
from dagcraft.world import WorldSpec, load_world

log = logging.getLogger("dagcraft.finetune")

MODES = ("constrained", "greedy", "feasible", "scaffold", "scripted")
MODEL_MODES = MODES[:3]
"""The modes a model decodes in by default; ``scaffold`` (the commander's ``scaffold``, in the
style of the adapter's data: ``named`` or ``plan``) is asked for by name, ``scripted`` is the
labellers' own reply (no model)."""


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
                   bits: int | None = None, scaffold: str = "off", copy_needs: bool = False):  # fmt: skip
    """The constrained template of a reply, exactly the hf backend's
    (``llm.assignment_format`` + ``llm.constrained_segments``): the dataset's keys in its order,
    free text for reasoning keys, a choice of option names (with ``bits``: only the options the
    DAG allows for that inventory, the commander's ``constrain: feasible``)."""
    from dagcraft.services.commander.llm import assignment_format, constrained_segments

    fmt = assignment_format(spec, reflection=reflection, bits=bits, scaffold=scaffold,
                            copy_needs=copy_needs)  # fmt: skip
    return constrained_segments(fmt, text_tokens)


class _Scorer:
    """One model's passes over the examples, sharing the system prompt's KV cache."""

    def __init__(self, model, tok, spec: WorldSpec, decoder=None, text_tokens: int = TEXT_TOKENS):
        import torch

        self.torch, self.model, self.tok, self.spec = torch, model, tok, spec
        self.text_tokens = text_tokens
        self.eos = [i for i in {tok.eos_token_id, tok.convert_tokens_to_ids("<|im_end|>")}
                    if isinstance(i, int) and i >= 0]  # fmt: skip
        sys_msgs = [{"role": "system", "content": prompts.system_prompt(spec)}]
        self.prefix = self._ids(self.tok.apply_chat_template(sys_msgs, tokenize=True))
        with torch.no_grad():
            self.prefix_cache = model(
                input_ids=torch.tensor([self.prefix]), use_cache=True
            ).past_key_values
        self._decoder = decoder  # one per model: its KV cache is kept between prompts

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

    @property
    def decoder(self):
        from dagcraft.services.commander.hf import ConstrainedDecoder

        if self._decoder is None:
            self._decoder = ConstrainedDecoder(self.model, self.tok)
        return self._decoder

    def constrained(self, messages: list[dict], reflection: bool, bits: int | None = None,
                    scaffold: str = "off", copy_needs: bool = False) -> str:  # fmt: skip
        segs = reply_segments(self.spec, reflection=reflection, bits=bits,
                              text_tokens=self.text_tokens, scaffold=scaffold,
                              copy_needs=copy_needs)  # fmt: skip
        return self.decoder.render(messages[:-1], segs)

    def constrained_weights(self, messages: list[dict], scaffold: bool = False,
                            check: bool = False, status: bool = False) -> str:  # fmt: skip
        """A weights reply as the hf backend decodes it (``llm.weights_format``; ``check``:
        the facts checklist first, ``commander.weights_check``; ``status``: its verdicts
        form, ``commander.weights_check_status``)."""
        from dagcraft.services.commander.llm import constrained_segments, weights_format

        fmt = weights_format(messages[-2]["content"], scaffold=scaffold,
                             spec=self.spec if check else None, status=status)  # fmt: skip
        return self.decoder.render(messages[:-1], constrained_segments(fmt, self.text_tokens))


OUTCOMES = ("match", "wrong", "infeasible", "unparseable")
TEXT_TOKENS_WORLDS = 384
"""Free-text budget per reasoning key across worlds: a 14-item world's checklist runs longer
than the thesis world's (up to ~290 SmolLM2 tokens with the ``plan`` trace)."""
GREEDY_TOKENS = {"options": 400, "weights": 256}
"""New tokens of a plain ``generate()`` reply across worlds, per query kind (the longest
dataset replies: ~260 and ~190 SmolLM2 tokens; ~340 options with the ``plan`` trace)."""
GREEDY_TOKENS_ONE_WORLD = 240
"""The same for one world's dataset (the thesis world's replies are shorter)."""


def kind_of(meta: Mapping) -> str:
    return meta.get("kind", "options")


def outcome(spec: WorldSpec, text: str, meta: dict) -> str:
    """'match' (the label's decision), 'wrong' (valid, another decision), 'infeasible' (an
    assignment naming real options the DAG rejects for this inventory) or 'unparseable'."""
    if kind_of(meta) == "weights":
        return weights_outcome(spec, text, meta)
    try:
        parsed = parse_assignment(text, spec, int(meta["bits"]))
    except ReplyError:
        return "infeasible" if _names_ok(spec, text) else "unparseable"
    return "match" if list(parsed.options) == list(meta["label"]) else "wrong"


def weights_outcome(spec: WorldSpec, text: str, meta: dict) -> str:
    """A weights reply read by the board's parser: 'match' when the weights the board would
    apply (clip, softmax budget, guardrails) are the label's, 'wrong' when they differ,
    'unparseable' when the board rejects the reply."""
    from dagcraft.finetune.multiworld import applied_weights
    from dagcraft.services.commander.mixing.report import parse_weights_reply

    try:
        parsed = parse_weights_reply(text, spec)
    except ValueError:
        return "unparseable"
    got = applied_weights(spec, parsed.logits, meta["allowed"])
    want = applied_weights(spec, meta["label"], meta["allowed"])
    return "match" if float(abs(got - want).max()) <= 1e-3 else "wrong"


REASONING_KEYS = (prompts.DAG_CHECK, prompts.REFLECTION, "reasoning")


def reasoning_match(text: str, reference: str) -> dict[str, bool]:
    """For each reasoning key of the dataset's reply (``dag_check``, ``reflection``, a weights
    reply's ``reasoning``): whether the model's reply has exactly that text. Not part of exact
    match (the decisions are), but it says whether the reasoning is the one trained (a wrong
    diagnosis can precede right options)."""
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


# ---- the breakdown -------------------------------------------------------------------------------

_GROUPS = ("all", "kind", "world", "seen world", "unseen world", "thesis world", "K", "depth",
           "traps", "no traps", "reflection", "no reflection")  # fmt: skip


def categories(row: Mapping, train_bits: set[int], train_worlds: set[str] = frozenset()) -> list[str]:  # fmt: skip
    """The groups a scored row counts in, from its example's meta: for one world's dataset
    phase, reflection prefix, SOA, inventory seen in training; across worlds the world, kind,
    K, depth (the phase), traps or none, reflection prompt or not (assignments), seen or
    unseen world, and the thesis world."""
    if "world" not in row:  # one world's dataset (the thesis's 6.9.4 split)
        return [
            "all", f"phase {row['phase']}",
            "with reflection prefix" if row["prior"] else "without reflection prefix",
            "soa" if row["soa"] else "no soa",
            "inventory seen in train" if row["bits"] in train_bits else "inventory unseen in train",
        ]  # fmt: skip
    kind = row["kind"]
    out = ["all", f"kind {kind}", f"world {row['world']}", f"K {row['agents']}",
           f"depth {row['phase']}", "traps" if row["traps"] else "no traps"]  # fmt: skip
    if kind == "options":  # the weights query has no reflection variant
        out.append("reflection" if row["reflection_prompt"] else "no reflection")
    if train_worlds:
        out.append("seen world" if row["world"] in train_worlds else "unseen world")
    if row.get("thesis"):
        out.append("thesis world" + ("" if row["world"] in train_worlds else " (unseen)"))
    return out


def _order(key: str) -> tuple:
    """'all' first, then the groups in :data:`_GROUPS` order, numbers in numeric order."""
    rank = next((i for i, g in enumerate(_GROUPS) if key == g or key.startswith(g + " ")),
                len(_GROUPS))  # fmt: skip
    head, _, tail = key.rpartition(" ")
    return (rank, head, int(tail)) if tail.isdigit() else (rank, key, -1)


def summarize(rows: Sequence[dict], modes: Sequence[str], train_bits: set[int],
              train_worlds: set[str] = frozenset()) -> dict:  # fmt: skip
    """Exact-match rates per category (:func:`categories`) and outcome counts per mode."""
    exact: dict[str, dict] = {}
    outcomes: dict[str, dict] = {}
    reasoning: dict[str, dict] = {}
    for mode in modes:
        groups: dict[str, list[bool]] = defaultdict(list)
        for r in rows:
            hit = r[mode]["outcome"] == "match"
            for k in categories(r, train_bits, train_worlds):
                groups[k].append(hit)
        exact[mode] = {
            k: {"n": len(v), "exact_match": round(sum(v) / len(v), 4)}
            for k, v in sorted(groups.items(), key=lambda kv: _order(kv[0]))
        }
        outcomes[mode] = {o: sum(r[mode]["outcome"] == o for r in rows) for o in OUTCOMES}
        hits: dict[str, list[bool]] = defaultdict(list)
        for r in rows:
            for k, ok in r[mode].get("reasoning", {}).items():
                hits[k].append(ok)
        reasoning[mode] = {k: {"n": len(v), "match": sum(v)} for k, v in hits.items()}
    return {"exact_match": exact, "outcomes": outcomes, "reasoning": reasoning}


_ROW_META = ("kind", "world", "agents", "layers", "traps", "thesis", "reflection_prompt")


def _row(meta: Mapping) -> dict:
    row = {"bits": meta["bits"], "phase": meta["phase"], "label": meta["label"],
           "prior": meta["prior"], "soa": meta["soa"]}  # fmt: skip
    if "world" in meta:
        row.update({k: meta[k] for k in _ROW_META if k in meta})
    return row


def _spec_for(meta: Mapping, spec: WorldSpec | None, specs: Mapping[str, WorldSpec]) -> WorldSpec:
    if "world" in meta and meta["world"] in specs:
        return specs[meta["world"]]
    if spec is None:
        raise ValueError(f"no world spec for an example of world {meta.get('world')!r}")
    return spec


def score_model(model, tok, spec: WorldSpec | None, records: Sequence[dict], train_bits: set[int],
                modes: Sequence[str], label: str = "", *, specs: Mapping[str, WorldSpec] | None = None,
                train_worlds: set[str] = frozenset(), text_tokens: int | None = None,
                max_new_tokens: int | None = None, scaffold_style: str = "named",
                scaffold_needs: str = "choose") -> dict:  # fmt: skip
    """Every metric for one model over ``records`` (dataset lines with their meta); ``specs``
    gives each world's spec by name (records across worlds), ``spec`` the one world's.
    ``text_tokens``: the constrained free-text budget per reasoning key (default
    :data:`TEXT_TOKENS`, across worlds :data:`TEXT_TOKENS_WORLDS`); ``max_new_tokens``: the
    greedy replies' (default :data:`GREEDY_TOKENS`); ``scaffold_style``: the ``scaffold`` mode's
    (``named``, ``plan`` or ``walk``, the dag_check style the model was trained on); ``scaffold_needs``:
    its need counts (``commander.scaffold_needs``)."""
    from tqdm import tqdm

    specs = specs or {}
    scorers: dict[str, _Scorer] = {}
    decoder = None
    ce_sum = correct = tokens = 0.0
    rows = []
    t0 = time.perf_counter()
    for rec in tqdm(records, desc=f"eval {label}".strip(), leave=False):
        meta, msgs = rec["meta"], rec["messages"]
        w = _spec_for(meta, spec, specs)
        key = meta.get("world", "")
        if key not in scorers:
            budget = text_tokens or (TEXT_TOKENS_WORLDS if "world" in meta else TEXT_TOKENS)
            scorers[key] = _Scorer(model, tok, w, decoder, text_tokens=budget)
        scorer = scorers[key]
        ce, ok_tok, n_tok = scorer.loss(msgs)
        ce_sum, correct, tokens = ce_sum + ce, correct + ok_tok, tokens + n_tok
        row = {**_row(meta), "loss": ce / max(n_tok, 1)}
        weights = kind_of(meta) == "weights"
        for mode in modes:
            if mode == "greedy":
                limit = max_new_tokens or (GREEDY_TOKENS["weights" if weights else "options"]
                                           if "world" in meta else GREEDY_TOKENS_ONE_WORLD)  # fmt: skip
                text = scorer.greedy(msgs, limit)
            elif weights:  # constrained and feasible alike: numbers have no DAG choice
                text = scorer.constrained_weights(msgs, scaffold=mode == "scaffold",
                                                  check=bool(meta.get("check")),
                                                  status=bool(meta.get("check_status")))  # fmt: skip
            else:  # constrained/scaffold (any option name) or feasible (the DAG's options)
                bits = meta["bits"] if mode == "feasible" else None
                style = scaffold_style if mode == "scaffold" else "off"
                text = scorer.constrained(msgs, bool(meta["reflection_prompt"]), bits,
                                          scaffold=style, copy_needs=scaffold_needs == "copy")  # fmt: skip
            row[mode] = {"reply": text, "outcome": outcome(w, text, meta),
                         "reasoning": reasoning_match(text, msgs[-1]["content"])}  # fmt: skip
        decoder = scorer._decoder
        rows.append(row)
    return {
        "n": len(records),
        "eval_loss": round(ce_sum / max(tokens, 1), 5),
        "mean_token_accuracy": round(correct / max(tokens, 1), 5),
        **summarize(rows, modes, train_bits, train_worlds),
        "wall_s": round(time.perf_counter() - t0, 1),
        "examples": rows,
    }


def scripted_reply(spec: WorldSpec, messages: list[dict], meta: Mapping) -> str:
    """The labellers answering the prompt itself: the frontier policy reads the situation
    report; the oracle plans for the inventory the prompt shows (with the dataset's
    reasoning text)."""
    from dagcraft.finetune.dataset import dag_check_text
    from dagcraft.services.commander.mixing.policy import FrontierWeights
    from dagcraft.services.commander.oracle import oracle_plan

    prompt = messages[-2]["content"]
    if kind_of(meta) == "weights":
        return FrontierWeights(spec, check=bool(meta.get("check")),
                               status=bool(meta.get("check_status"))).ask_weights(prompt)[0]  # fmt: skip
    line = next(x for x in prompt.splitlines() if x.startswith("Inventory: "))
    inv = json.loads(line[len("Inventory: ") :])
    bits = spec.bits(k for k, v in inv.items() if v)
    return prompts.reply_text(spec, oracle_plan(spec, bits), dag_check=dag_check_text(spec, bits))


def score_scripted(spec: WorldSpec | None, records: Sequence[dict], train_bits: set[int], *,
                   specs: Mapping[str, WorldSpec] | None = None,
                   train_worlds: set[str] = frozenset()) -> dict:  # fmt: skip
    """The ``scripted`` mode: the labellers' replies, scored like a model's."""
    specs = specs or {}
    rows = []
    t0 = time.perf_counter()
    for rec in records:
        meta, msgs = rec["meta"], rec["messages"]
        w = _spec_for(meta, spec, specs)
        text = scripted_reply(w, msgs, meta)
        rows.append({**_row(meta), "scripted": {
            "reply": text, "outcome": outcome(w, text, meta),
            "reasoning": reasoning_match(text, msgs[-1]["content"])}})  # fmt: skip
    return {"n": len(records), "eval_loss": None, "mean_token_accuracy": None,
            **summarize(rows, ["scripted"], train_bits, train_worlds),
            "wall_s": round(time.perf_counter() - t0, 2), "examples": rows}  # fmt: skip


# ---- which examples ------------------------------------------------------------------------------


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


def _strata_order(strata: Sequence[tuple[str, int]]) -> list[tuple[str, int]]:
    """The (kind, phase) strata in the order a small sample should visit them: the kinds in
    turn, each next phase as far as possible from the phases taken already."""
    left = sorted(strata, key=lambda s: (KIND_ORDER.get(s[0], 9), s[1]))
    out: list[tuple[str, int]] = []
    while left:

        def score(s):
            same = sum(o[0] == s[0] for o in out)
            dist = min((abs(o[1] - s[1]) for o in out), default=0)
            return (same, -dist, s[1], KIND_ORDER.get(s[0], 9))

        best = min(left, key=score)
        out.append(best)
        left.remove(best)
    return out


KIND_ORDER = {"options": 0, "weights": 1}


def sample_per_world(records: Sequence[dict], n: int, seed: int = 0) -> list[dict]:
    """``n`` examples of each world, seeded and stratified: the (kind, phase) strata in
    :func:`_strata_order`, one example of each in turn (each stratum's examples in a shuffled
    order, the seed and the world's name seeding it), until ``n`` or the world runs out. File
    order is kept among the chosen."""
    by_world: dict[str, list[int]] = defaultdict(list)
    for i, r in enumerate(records):
        by_world[r["meta"].get("world", "")].append(i)
    keep: list[int] = []
    for world, idx in by_world.items():
        rng = random.Random(f"{seed}:{world}")
        strata: dict[tuple[str, int], list[int]] = defaultdict(list)
        for i in idx:
            m = records[i]["meta"]
            strata[(kind_of(m), int(m["phase"]))].append(i)
        for q in strata.values():
            rng.shuffle(q)
        order = _strata_order(list(strata))
        picked: list[int] = []
        while len(picked) < n and any(strata[s] for s in order):
            for s in order:
                if strata[s] and len(picked) < n:
                    picked.append(strata[s].pop())
        keep += picked
    return [records[i] for i in sorted(keep)]


def world_records(directory: str | Path, *, seed: int = 0, states_per_world: int = 32,
                  weights_dag: bool = True, weights_check: bool = False,
                  weights_check_status: bool = False, dag_check: str = "named") -> tuple[list[dict], dict[str, WorldSpec]]:  # fmt: skip
    """The examples of every world file in ``directory`` (both kinds, drawn as the dataset
    draws a world's; ``weights_dag``: as ``WorldsConfig.weights_dag``), and the specs by
    name. Any valid world file works."""
    from dagcraft.finetune.multiworld import World, WorldsConfig, generator_origin, is_thesis
    from dagcraft.finetune.multiworld import world_examples as examples_of

    cfg = WorldsConfig(seed=seed, states_per_world=states_per_world, weights_dag=weights_dag,
                       weights_check=weights_check, weights_check_status=weights_check_status,
                       dag_check=dag_check)  # fmt: skip
    records: list[dict] = []
    specs: dict[str, WorldSpec] = {}
    files = sorted(Path(directory).glob("*.yaml"))
    if not files:
        raise ValueError(f"no world file (*.yaml) in {directory}")
    for f in files:
        spec = load_world(f)
        if spec.name in specs:
            raise ValueError(f"{f}: a second world named {spec.name!r}")
        seed_, vocab = generator_origin(spec)
        specs[spec.name] = spec
        w = World(spec, "eval", seed_, vocab, str(f), thesis=is_thesis(spec))
        records += examples_of(w, cfg)
    return records, specs


# ---- the evaluation ------------------------------------------------------------------------------


def evaluate(*, adapter: str | Path | None = None, base: str | None = None,
             data: str | Path | None = None, limit: int | None = None,
             modes: Sequence[str] = MODEL_MODES, include_base: bool = True,
             out: str | Path | None = None, threads: int | None = None,
             per_phase: int | None = None,
             base_report: str | Path | None = None,
             worlds: str | Path | None = None, per_world: int | None = None,
             seed: int = 0, text_tokens: int | None = None,
             max_new_tokens: int | None = None, weights_dag: bool | None = None,
             scaffold_needs: str = "choose") -> dict:  # fmt: skip
    """Score the base model and/or the adapter on ``val.jsonl`` (or a per-phase subset), or on
    the worlds of the folder ``worlds`` (``per_world`` examples of each); write and return the
    report. ``base_report`` reuses the base model's scores from an earlier run. The
    ``scripted`` mode scores the labellers (no model needed). With ``worlds``, the examples are
    drawn in the adapter's data style (its ``dataset_dag_check``; its ``dataset_weights_dag``,
    false for an adapter whose config predates it) unless ``weights_dag`` says otherwise."""
    from dagcraft.finetune.multiworld import load_dataset_worlds, train_world_names

    for m in modes:
        if m not in MODES:
            raise ValueError(f"unknown decoding mode {m!r} (allowed: {', '.join(MODES)})")
    model_modes = [m for m in modes if m != "scripted"]
    meta = adapter_meta(adapter)
    base = base or meta.get("base_model") or "smollm2"
    cfg = meta.get("config") or {}
    train_data = default_data_dir(meta)
    style = cfg.get("dataset_dag_check") or "named"
    scaffold_style = style if style in ("plan", "walk") else "named"
    if weights_dag is None:  # an adapter trained before the setting saw the report alone
        weights_dag = bool(cfg.get("dataset_weights_dag", not meta))
    spec: WorldSpec | None = None
    if worlds is not None:
        records, specs = world_records(
            worlds, seed=seed, weights_dag=weights_dag, dag_check=style,
            weights_check=bool(cfg.get("dataset_weights_check", False)),
            weights_check_status=bool(cfg.get("dataset_weights_check_status", False)),
        )  # fmt: skip
        data_dir = None
    else:
        data_dir = Path(data) if data else train_data
        if data_dir is None or not (data_dir / "val.jsonl").exists():
            raise FileNotFoundError(f"no val.jsonl under {data_dir}: pass --data or --worlds")
        specs = load_dataset_worlds(data_dir)
        spec = None if specs else load_world(cfg.get("world"))
        records = read_jsonl(data_dir / "val.jsonl")
        train_data = train_data or data_dir
    if per_world:
        records = sample_per_world(records, per_world, seed)
    records = select(records, limit=limit, per_phase=per_phase)
    train_worlds = train_world_names(train_data) if adapter else set()
    train_file = (data_dir or Path(".")) / "train.jsonl"
    train_bits = {r["meta"]["bits"] for r in read_jsonl(train_file)} if (
        data_dir is not None and not specs and train_file.exists()) else set()  # fmt: skip
    names = sorted({r["meta"]["world"] for r in records if "world" in r["meta"]})
    report: dict = {"base_model": base, "adapter": str(adapter) if adapter else None,
                    "data": str(data_dir) if data_dir else None,
                    "worlds": str(worlds) if worlds is not None else None,
                    "world_names": names, "per_world": per_world, "seed": seed,
                    "text_tokens": text_tokens, "max_new_tokens": max_new_tokens,
                    "scaffold_style": scaffold_style, "scaffold_needs": scaffold_needs,
                    "weights_dag": weights_dag,
                    "n": len(records), "modes": list(modes), "models": {}}  # fmt: skip
    runs = ([("base", None)] if include_base or adapter is None else []) + (
        [("adapter", adapter)] if adapter else []
    )
    if not model_modes:
        runs = []
    if base_report and runs:  # the base model's scores from an earlier run on the same examples
        prev = json.loads(Path(base_report).read_text(encoding="utf-8"))
        if [r["bits"] for r in prev["models"]["base"]["examples"]] != [
            r["meta"]["bits"] for r in records
        ]:
            raise ValueError(f"{base_report} was computed on other examples")
        base_res = prev["models"]["base"]
        for r, rec in zip(base_res["examples"], records, strict=True):
            w = _spec_for(rec["meta"], spec, specs)
            for mode in model_modes:
                r[mode]["outcome"] = outcome(w, r[mode]["reply"], rec["meta"])
                r[mode]["reasoning"] = reasoning_match(
                    r[mode]["reply"], rec["messages"][-1]["content"]
                )
        base_res.update(summarize(base_res["examples"], model_modes, train_bits, train_worlds))
        base_res.pop("invalid_replies", None)
        report["models"]["base"] = base_res
        runs = [r for r in runs if r[0] != "base"]
    if runs:
        import torch

        from dagcraft.services.commander.hf import load_model

        if threads:
            torch.set_num_threads(threads)
        path = resolve_base(base)
        for name, ad in runs:
            model, tok = load_model(path, adapter=str(ad) if ad else None)
            log.info("eval %s (%s%s) on %d examples", name, base, f" + {ad}" if ad else "",
                     len(records))  # fmt: skip
            report["models"][name] = score_model(model, tok, spec, records, train_bits,
                                                 model_modes, name, specs=specs,
                                                 train_worlds=train_worlds,
                                                 text_tokens=text_tokens,
                                                 max_new_tokens=max_new_tokens,
                                                 scaffold_style=scaffold_style,
                                                 scaffold_needs=scaffold_needs)  # fmt: skip
            del model
    if "scripted" in modes:
        report["models"]["scripted"] = score_scripted(spec, records, train_bits, specs=specs,
                                                      train_worlds=train_worlds)  # fmt: skip
    if out:
        target = Path(out)
    elif adapter:
        target = Path(adapter) / "eval.json"
    elif data_dir is not None:
        target = data_dir / "eval.json"
    else:
        target = Path("runs") / "finetune" / f"eval-{Path(str(worlds)).name}.json"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    report["written_to"] = str(target)
    return report


def json_summary(report: dict) -> dict:
    """The one-object summary ``--json`` prints last: exact match per model and mode, overall
    and per world (by world name), with the examples' count."""
    out: dict = {"n": report["n"], "worlds": report.get("world_names", []), "exact_match": {}}
    for name, res in report["models"].items():
        per_mode = {}
        for mode, groups in res["exact_match"].items():
            per_mode[mode] = {
                "overall": groups["all"]["exact_match"] if "all" in groups else None,
                "n": groups["all"]["n"] if "all" in groups else 0,
                "per_world": {k[len("world "):]: v["exact_match"]
                              for k, v in groups.items() if k.startswith("world ")},
            }  # fmt: skip
        out["exact_match"][name] = per_mode
    if report.get("written_to"):
        out["report"] = report["written_to"]
    return out


def table(report: dict) -> str:
    """The models side by side: losses, token accuracy, exact match per split and mode."""
    names = list(report["models"])
    res = report["models"]
    lines = [f"{'metric':<60}" + "".join(f"{n:>12}" for n in names)]

    def row(label: str, values: list) -> None:
        lines.append(f"{label:<60}" + "".join(f"{v:>12}" for v in values))

    def num(v, fmt: str) -> str:
        return format(v, fmt) if isinstance(v, int | float) else "-"

    row("eval loss (reply tokens)", [num(res[n]["eval_loss"], ".4f") for n in names])
    row("mean token accuracy", [num(res[n]["mean_token_accuracy"], ".2%") for n in names])
    for mode in report["modes"]:
        have = [n for n in names if mode in res[n]["outcomes"]]
        if not have:
            continue
        for o in OUTCOMES[1:]:
            row(f"{o} replies ({mode})",
                [res[n]["outcomes"][mode][o] if n in have else "-" for n in names])  # fmt: skip
        for k in REASONING_KEYS:
            got = [res[n].get("reasoning", {}).get(mode, {}).get(k) for n in names]
            if any(got):
                row(f"{k} text = the dataset's ({mode})",
                    [f"{g['match']}/{g['n']}" if g else "-" for g in got])  # fmt: skip
        for k in res[have[0]]["exact_match"][mode]:
            cells = []
            for n in names:
                g = res[n]["exact_match"].get(mode, {}).get(k)
                cells.append(f"{g['exact_match']:.1%}" if g else "-")
            n_k = res[have[0]]["exact_match"][mode][k]["n"]
            row(f"exact match {mode}: {k} (n={n_k})", cells)
    return "\n".join(lines)


def print_table(report: dict) -> None:
    print(table(report))
    if report.get("written_to"):
        print(f"report: {report['written_to']}")
