"""The fine-tuning pipeline (finetune/): dataset, config, masking, a tiny training run, loading
the adapter into the commander's hf backend, export, and evaluation. Everything on the tiny
random model (finetune/tiny.py), one torch thread."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("trl")

from dagcraft.contracts import Trigger  # noqa: E402
from dagcraft.finetune import dataset as ds  # noqa: E402
from dagcraft.finetune.config import ConfigError, config_from_text, load_config  # noqa: E402
from dagcraft.services.commander import prompts  # noqa: E402
from dagcraft.services.commander.oracle import oracle_plan  # noqa: E402
from dagcraft.services.commander.replies import parse_assignment  # noqa: E402
from dagcraft.world import load_world  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "finetune" / "configs"


@pytest.fixture(autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def spec():
    return load_world()


@pytest.fixture(scope="module")
def default_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data")
    report = ds.make_dataset(None, out, ds.DatasetConfig())
    return out, report


# ---- dataset ------------------------------------------------------------------------------------


def test_dataset_counts_and_determinism(default_data, tmp_path):
    out, report = default_data
    assert report["raw"]["examples"] == 1200
    assert report["train"]["examples"] == 2160 and report["val"]["examples"] == 120
    assert len(ds.read_jsonl(out / "train.jsonl")) == 2160
    assert len(ds.read_jsonl(out / "val.jsonl")) == 120
    again = tmp_path / "again"
    ds.make_dataset(None, again, ds.DatasetConfig())
    for f in ("train.jsonl", "val.jsonl"):
        assert (out / f).read_bytes() == (again / f).read_bytes()
    other = tmp_path / "seed1"
    ds.make_dataset(None, other, ds.DatasetConfig(seed=1))
    assert (out / "val.jsonl").read_bytes() != (other / "val.jsonl").read_bytes()
    # train is the 1,080 training examples twice; no validation example is among them
    train = [json.dumps(r) for r in ds.read_jsonl(out / "train.jsonl")]
    assert len(set(train)) <= 1080 and all(train.count(t) % 2 == 0 for t in set(train[:50]))
    assert json.loads((out / "stats.json").read_text())["val"]["examples"] == 120


def test_phases_balanced_and_derived(spec, default_data):
    _, report = default_data
    by_phase = ds.phases(spec)
    assert len(by_phase) == 6 and all(by_phase.values())  # six for the default world
    assert ds.n_phases(spec) == 6
    assert sorted(b for v in by_phase.values() for b in v) == ds.reachable_states(spec)
    assert report["raw"]["per_phase"] == {str(p): 200 for p in range(6)}
    assert 0 in ds.reachable_states(spec)
    # nothing unreachable: pickaxe without wood, say
    assert spec.bits(["pickaxe"]) not in ds.reachable_states(spec)


def test_soa_and_reflection_rates(spec, tmp_path):
    raw = ds.build_examples(spec, ds.DatasetConfig(n=3000, seed=3))
    nonempty = sum(e.source_bits != 0 for e in raw) / len(raw)
    soa = sum(e.soa for e in raw) / len(raw)
    prior = sum(e.prior for e in raw) / len(raw)
    assert abs(soa - 0.1 * nonempty) < 0.02, soa
    assert abs(prior - 0.4) < 0.03, prior
    for e in raw:
        if e.soa:  # exactly one held item zeroed
            gone = e.source_bits & ~e.bits
            assert e.bits & ~e.source_bits == 0 and gone and gone & (gone - 1) == 0
        else:
            assert e.bits == e.source_bits
        if e.prior:
            assert e.reflection_prompt and all(t == Trigger.STALE for t in e.triggers)
            assert e.messages[1]["content"].startswith("You previously chose ")
            assert '"reflection"' in e.messages[2]["content"]


def test_labels_are_the_oracles(spec, default_data):
    out, _ = default_data
    rows = ds.read_jsonl(out / "val.jsonl") + ds.read_jsonl(out / "train.jsonl")[:300]
    assert any(r["meta"]["soa"] for r in rows) and any(not r["meta"]["soa"] for r in rows)
    for r in rows:
        m, (system, user, assistant) = r["meta"], r["messages"]
        assert [system["role"], user["role"], assistant["role"]] == ["system", "user", "assistant"]
        # the label is the oracle's plan for the inventory the prompt shows (corrupted by SOA)
        assert tuple(m["label"]) == oracle_plan(spec, m["bits"])
        if not m["soa"]:
            assert tuple(m["label"]) == oracle_plan(spec, m["source_bits"])
        assert parse_assignment(assistant["content"], spec, m["bits"]).options == tuple(m["label"])
        assert system["content"] == prompts.system_prompt(spec)
        assert f"Inventory: {prompts.inventory_text(spec, m['bits'])}" in user["content"]
        # the exact run-time text (prompts.messages) for the same state
        state = prompts.PromptState(m["bits"], tuple(m["options"]), tuple(m["triggers"]))
        prior = user["content"].split("\n\n", 1)[0] if m["prior"] else None
        expect = prompts.messages(spec, state, reflection=m["reflection_prompt"],
                                  stale_steps=150, prior=prior)  # fmt: skip
        assert expect == [system, user]
        # the reasoning walks the DAG (each item's value, an unheld item's needs and whether
        # they are had), then lists the DAG's feasible options
        check = json.loads(assistant["content"])["dag_check"]
        style = ds.DatasetConfig().dag_check
        steps, feasible = check.split(". Feasible: ")
        inv = json.loads(prompts.inventory_text(spec, m["bits"]))
        for step, name in zip(steps.split("; "), spec.topo_order, strict=True):
            sub = spec.subtask_by_name[name]
            words = step.split()
            assert words[:2] == [sub.produces, str(inv[sub.produces])]
            if inv[sub.produces]:
                assert words[2:] == ["done"]
            else:
                ready = all(inv[n] for n in sub.requires)
                needs = [w for n in sub.requires for w in (n, str(inv[n]))]
                verdict = ["blocked"]
                if ready:  # the named style also names the option a ready item's subtask is
                    verdict = ["ready"] + ([sub.option] if style == "named" else [])
                assert words[2:] == (["needs"] if needs else []) + needs + verdict
        names = [s.option for s in spec.available(m["bits"])]
        if names:
            assert set(feasible.rstrip(".").split(", ")) == set(names)
            ready = [spec.subtask_by_name[n].option for n, st in
                     zip(spec.topo_order, steps.split("; "), strict=True) if " ready" in st]  # fmt: skip
            assert feasible.rstrip(".").split(", ") == ready
        else:
            assert feasible == "none (all done)."


@pytest.mark.parametrize(
    ("style", "check"),
    [
        ("feasible", "Feasible: CRAFT_PICKAXE, BUILD_BRIDGE."),
        (
            "inventory",
            "wood: 1, stone: 1, pickaxe: 0, iron: 0, sword: 0, armor: 0, bridge: 0, "
            "enemy: 0, gold: 0. Feasible: CRAFT_PICKAXE, BUILD_BRIDGE.",
        ),
        (
            "checklist",
            "wood 1 done; stone 1 done; pickaxe 0 needs wood 1 stone 1 ready; iron 0 "
            "needs pickaxe 0 blocked; sword 0 needs iron 0 blocked; armor 0 needs iron "
            "0 blocked; bridge 0 needs wood 1 ready; enemy 0 needs bridge 0 sword 0 "
            "armor 0 blocked; gold 0 needs enemy 0 blocked. Feasible: CRAFT_PICKAXE, "
            "BUILD_BRIDGE.",
        ),
        (
            "named",
            "wood 1 done; stone 1 done; pickaxe 0 needs wood 1 stone 1 ready CRAFT_PICKAXE; iron 0 "
            "needs pickaxe 0 blocked; sword 0 needs iron 0 blocked; armor 0 needs iron "
            "0 blocked; bridge 0 needs wood 1 ready BUILD_BRIDGE; enemy 0 needs bridge 0 sword 0 "
            "armor 0 blocked; gold 0 needs enemy 0 blocked. Feasible: CRAFT_PICKAXE, "
            "BUILD_BRIDGE.",
        ),
    ],
)
def test_reasoning_styles(spec, style, check):
    rng = __import__("random").Random(0)
    cfg = ds.DatasetConfig(dag_check=style, soa_p=0.0)
    ex = ds.draw_example(spec, spec.bits(["wood", "stone"]), 1, rng, cfg)
    assert json.loads(ex.messages[-1]["content"])["dag_check"] == check


def test_an_unknown_reasoning_style_is_refused():
    with pytest.raises(
        ValueError, match="dag_check: must be one of named, checklist, inventory, feasible"
    ):
        ds.DatasetConfig(dag_check="prose").validate()


# ---- config -------------------------------------------------------------------------------------


def test_presets_load_and_table6():
    q = load_config(CONFIGS / "qwen2.5-7b-qlora.yaml")
    assert q.base_model == "Qwen/Qwen2.5-7B-Instruct"
    assert (q.load_in_4bit, q.bnb_4bit_quant_type, q.bnb_4bit_use_double_quant) == (
        True,
        "nf4",
        True,
    )
    assert q.bnb_4bit_compute_dtype == "bfloat16"
    assert (q.lora_r, q.lora_alpha, q.lora_dropout) == (16, 32, 0.05)
    assert set(q.target_modules) == {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj",
                                     "up_proj", "down_proj"}  # fmt: skip
    assert (q.num_train_epochs, q.per_device_train_batch_size, q.gradient_accumulation_steps) == (
        1,
        1,
        8,
    )
    assert (q.learning_rate, q.lr_scheduler_type, q.warmup_ratio) == (2e-4, "cosine", 0.1)
    assert (q.optim, q.max_length, q.gradient_checkpointing) == ("paged_adamw_8bit", 1024, True)
    assert load_config("tiny").base_model == "tiny"  # by preset name too
    cpu = load_config(CONFIGS / "smollm2-cpu.yaml")
    assert (cpu.base_model, cpu.trainer, cpu.layers_to_transform) == (
        "smollm2", "cached", list(range(22, 30)))  # fmt: skip
    assert (cpu.num_train_epochs, cpu.train_limit) == (1, None)


def test_config_errors_name_file_line_and_key():
    with pytest.raises(ConfigError, match=r"cfg\.yaml:2: lora_rank: unknown key"):
        config_from_text("name: x\nlora_rank: 8\n", "cfg.yaml")
    with pytest.raises(ConfigError, match=r"cfg\.yaml:1: lora_r: expected an integer"):
        config_from_text("lora_r: big\n", "cfg.yaml")
    with pytest.raises(ConfigError, match=r"cfg\.yaml:3: optim: must be one of"):
        config_from_text("name: x\nlora_r: 4\noptim: lion\n", "cfg.yaml")
    with pytest.raises(ConfigError, match=r"target_modules\[1\]: expected a string"):
        config_from_text("target_modules: [q_proj, 3]\n", "cfg.yaml")
    with pytest.raises(ConfigError, match=r"cfg\.yaml:1: trainer: must be one of trl, cached"):
        config_from_text("trainer: fast\n", "cfg.yaml")


# ---- training on the tiny model ------------------------------------------------------------------


def _tiny_cfg(out: Path, **kw):
    cfg = load_config(CONFIGS / "tiny.yaml")
    cfg.output_dir = str(out)
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def test_the_built_in_dataset_is_rebuilt_when_its_settings_change(tmp_path):
    from dagcraft.finetune.train import dataset_dir

    def first_check(d):
        return json.loads(ds.read_jsonl(d / "val.jsonl")[0]["messages"][-1]["content"])["dag_check"]

    cfg = _tiny_cfg(tmp_path, dataset_n=60, dataset_dag_check="feasible")
    d = dataset_dir(cfg)
    before = first_check(d)
    assert before.startswith("Feasible: ")
    mtime = (d / "train.jsonl").stat().st_mtime_ns
    assert dataset_dir(cfg) == d and (d / "train.jsonl").stat().st_mtime_ns == mtime  # reused
    cfg.dataset_dag_check = "checklist"
    dataset_dir(cfg)
    after = first_check(d)
    assert after != before and after.endswith(before)  # the same state, reasoned item by item
    assert json.loads((d / "stats.json").read_text())["config"]["dag_check"] == "checklist"


def test_label_masking_covers_exactly_the_reply(tmp_path):
    from dagcraft.finetune.train import build_trainer

    trainer = build_trainer(_tiny_cfg(tmp_path, train_limit=6, eval_limit=2), progress=False)
    tok = trainer.processing_class
    rows = [trainer.train_dataset[i] for i in range(4)]
    batch = trainer.data_collator(rows)
    for i in range(len(rows)):
        ids, labels = batch["input_ids"][i].tolist(), batch["labels"][i].tolist()
        kept = [k for k, lab in enumerate(labels) if lab != -100]
        assert kept == list(range(kept[0], kept[-1] + 1))  # one block
        assert all(labels[k] == ids[k] for k in kept)
        # everything before it is the prompt, exactly as the chat template renders it
        src = json.loads(json.dumps(trainer.train_dataset[i]))
        prompt = tok.apply_chat_template(src["prompt"], tokenize=True, add_generation_prompt=True)
        prompt = prompt["input_ids"] if hasattr(prompt, "keys") else prompt
        assert ids[: kept[0]] == list(prompt)
        reply = src["completion"][0]["content"]
        assert tok.decode([ids[k] for k in kept]).rstrip("\n") == reply + "<|im_end|>"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from dagcraft.finetune.train import train

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("tiny-run")
    return train(_tiny_cfg(out), progress=False), out


def test_tiny_training_saves_an_adapter_the_backend_loads(tiny_run, spec):
    from dagcraft.finetune.evaluate import reply_segments
    from dagcraft.finetune.train import tiny_model_dir
    from dagcraft.services.commander import hf

    metrics, out = tiny_run
    adapter = out / "adapter"
    assert metrics["steps"] == 2 and (adapter / "adapter_model.safetensors").exists()
    assert json.loads((adapter / "finetune.json").read_text())["base_model"] == "tiny"
    logged = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert any("loss" in r and "mean_token_accuracy" in r for r in logged)
    assert any("eval_loss" in r for r in logged)
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    model, tok = hf.load_model(str(tiny_model_dir()), adapter=str(adapter))
    assert any(torch.count_nonzero(p) for n, p in model.named_parameters() if "lora_B" in n)
    state = prompts.PromptState(spec.bits(["wood"]), (0, 1), (Trigger.SUCCESS, Trigger.NONE))
    msgs = prompts.messages(spec, state, reflection=True, stale_steps=150)
    text = hf.ConstrainedDecoder(model, tok).render(msgs, reply_segments(spec, reflection=False))
    reply = json.loads(text)
    names = {o.name for o in spec.options}
    assert reply["agent_0_option"] in names and reply["agent_1_option"] in names


def test_export_merges_into_a_loadable_model(tiny_run, tmp_path):
    from transformers import AutoModelForCausalLM

    from dagcraft.finetune.export import export
    from dagcraft.finetune.train import tiny_model_dir
    from dagcraft.services.commander import hf

    _, out = tiny_run
    info = export(out / "adapter", tmp_path / "merged")
    merged_dir = Path(info["out"])
    modelfile = (merged_dir / "Modelfile").read_text()
    assert "FROM .\n" in modelfile and "<|im_start|>{{ .Role }}" in modelfile
    assert 'PARAMETER stop "<|im_end|>"' in modelfile
    assert (
        list(merged_dir.glob("*.safetensors")) and not (merged_dir / "adapter_config.json").exists()
    )
    merged = AutoModelForCausalLM.from_pretrained(merged_dir, dtype=torch.float32).eval()
    peft_model, _ = hf.load_model(str(tiny_model_dir()), adapter=str(out / "adapter"))
    x = torch.tensor([[5, 17, 42, 99, 7]])
    with torch.no_grad():
        assert torch.allclose(merged(input_ids=x).logits, peft_model(input_ids=x).logits, atol=1e-4)


def test_eval_reports_both_models(tiny_run, spec):
    from dagcraft.finetune.evaluate import evaluate, outcome, reasoning_match, table

    _, out = tiny_run
    report = evaluate(adapter=out / "adapter", limit=3, out=out / "eval.json")
    assert set(report["models"]) == {"base", "adapter"}
    for res in report["models"].values():
        assert res["n"] == 3 and 0.0 <= res["mean_token_accuracy"] <= 1.0
        for mode in ("constrained", "greedy", "feasible"):
            assert res["exact_match"][mode]["all"]["n"] == 3
        assert res["outcomes"]["constrained"]["unparseable"] == 0  # constrained JSON always parses
        # limited to the DAG's options: never infeasible, and right wherever constrained was
        assert (
            res["outcomes"]["feasible"]["infeasible"]
            == res["outcomes"]["feasible"]["unparseable"]
            == 0
        )
        for row in res["examples"]:
            if row["constrained"]["outcome"] == "match":
                assert row["feasible"]["outcome"] == "match"
        assert sum(res["outcomes"]["greedy"].values()) == 3
        assert res["reasoning"]["greedy"]["dag_check"]["n"] == 3  # every reply has a dag_check
    assert "exact match greedy: all (n=3)" in table(report)
    # reasoning: each of the reference's reasoning texts, compared exactly
    ref = json.dumps({"reflection": "IDLE makes no progress.", "dag_check": "Feasible: X.",
                      "agent_0_option": "IDLE", "agent_1_option": "IDLE"})  # fmt: skip
    same = json.dumps({"reflection": "IDLE makes no progress.", "dag_check": "Feasible: Y.",
                       "agent_0_option": "IDLE", "agent_1_option": "IDLE"})  # fmt: skip
    assert reasoning_match(same, ref) == {"dag_check": False, "reflection": True}
    assert reasoning_match("not json", ref) == {"dag_check": False, "reflection": False}
    assert reasoning_match(same, "not json") == {}  # a broken reference line compares nothing
    # outcomes: the parser's verdict, with the DAG check told apart from bad JSON
    meta = {"bits": 0, "label": [0, 1]}
    for a0, a1, verdict in [("COLLECT_WOOD", "COLLECT_STONE", "match"),
                            ("IDLE", "COLLECT_STONE", "wrong"),
                            ("MINE_IRON", "IDLE", "infeasible"),
                            ("DANCE", "IDLE", "unparseable")]:  # fmt: skip
        reply = json.dumps({"agent_0_option": a0, "agent_1_option": a1})
        assert outcome(spec, reply, meta) == verdict, (a0, a1)
    assert json.loads((out / "eval.json").read_text())["n"] == 3


def test_eval_loss_with_the_prefix_cache_equals_a_full_pass(tiny_run, spec):
    """The scorer reuses the system prompt's KV cache; the loss must be the uncached one."""
    from dagcraft.finetune.evaluate import _Scorer
    from dagcraft.finetune.train import tiny_model_dir
    from dagcraft.services.commander import hf

    _, out = tiny_run
    model, tok = hf.load_model(str(tiny_model_dir()), adapter=str(out / "adapter"))
    rec = ds.read_jsonl(out / "data" / "val.jsonl")[0]
    scorer = _Scorer(model, tok, spec)
    ce, _, n = scorer.loss(rec["messages"])
    prompt = tok.apply_chat_template(
        rec["messages"][:-1], tokenize=True, add_generation_prompt=True
    )
    full = tok.apply_chat_template(rec["messages"], tokenize=True)
    prompt, full = (p["input_ids"] if hasattr(p, "keys") else p for p in (prompt, full))
    labels = torch.tensor([[-100] * len(prompt) + list(full[len(prompt) :])])
    with torch.no_grad():
        ref = model(input_ids=torch.tensor([full]), labels=labels).loss
    assert n == len(full) - len(prompt)
    assert ce / n == pytest.approx(float(ref), rel=1e-4)
    assert scorer.greedy(rec["messages"]) == scorer.greedy(rec["messages"])  # cache not mutated


def test_four_bit_unavailable_says_so_and_proceeds(tmp_path, monkeypatch, caplog):
    from dagcraft.finetune import train as tr

    monkeypatch.setattr(tr, "four_bit_support", lambda device: (False, "no NF4 kernels here"))
    with caplog.at_level(logging.WARNING, logger="dagcraft.finetune"):
        model, _, quantized = tr.load_base(_tiny_cfg(tmp_path, load_in_4bit=True), "cpu")
    assert not quantized and next(model.parameters()).dtype == torch.float32
    assert "cannot: no NF4 kernels here" in caplog.text and "WITHOUT quantization" in caplog.text


# ---- the CPU trainer with the frozen layers cached (finetune/cached.py) -------------------------


def test_cached_loss_equals_a_full_forward_pass(spec, tmp_path):
    """The cached path (frozen layers once, adapted layers every step, LM head at the reply only)
    must give the loss of the whole PEFT model, with a non-zero adapter, and the same gradient."""
    from peft import LoraConfig, get_peft_model

    from dagcraft.finetune import cached
    from dagcraft.finetune.train import load_base

    cfg = _tiny_cfg(tmp_path, trainer="cached", layers_to_transform=[1])
    model, tok, _ = load_base(cfg, "cpu")
    pm = get_peft_model(model, LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0,
                                          target_modules=list(cfg.target_modules),
                                          layers_to_transform=[1], task_type="CAUSAL_LM"))  # fmt: skip
    torch.manual_seed(0)
    for name, p in pm.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(p, std=0.5)  # B starts at 0: make the adapter matter
    pm.eval()
    data = tmp_path / "data"
    ds.make_dataset(None, data, ds.DatasetConfig(n=20))
    msgs = ds.read_jsonl(data / "val.jsonl")[0]["messages"]
    ids, start = cached.encode(tok, msgs, cfg.max_length)
    top = cached.TopLayers(pm, cached.cache_layer(cfg, 2))
    assert top.k == 1
    t = torch.tensor(ids)
    ex = cached.Example(t, start, top.bottom(t))
    ce, _, n = cached._scores(top, ex, lambda: torch.autocast("cpu", enabled=False))
    labels = torch.tensor([[-100] * start + ids[start:]])
    ref = pm(input_ids=t[None], labels=labels).loss
    assert n == len(ids) - start
    assert float(ce.detach()) / n == pytest.approx(float(ref), rel=1e-5)
    lora = [p for name, p in pm.named_parameters() if "lora_A" in name]
    (ce / n).backward()
    mine = [p.grad.clone() for p in lora]
    pm.zero_grad()
    ref.backward()
    for a, b in zip(mine, (p.grad for p in lora), strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)


def test_cached_trainer_learns_and_saves_an_adapter_the_backend_loads(spec, tmp_path):
    from dagcraft.finetune.evaluate import reply_segments
    from dagcraft.finetune.train import tiny_model_dir, train
    from dagcraft.services.commander import hf

    cfg = _tiny_cfg(tmp_path, trainer="cached", layers_to_transform=[1], train_limit=2,
                    max_steps=12, gradient_accumulation_steps=2, learning_rate=5e-2,
                    lora_dropout=0.0, warmup_ratio=0.0, lr_scheduler_type="constant")  # fmt: skip
    metrics = train(cfg, progress=False)
    assert metrics["trainer"] == "cached" and metrics["steps"] == 12
    assert metrics["cached_layer"] == 1 and metrics["distinct_train_examples"] <= 2
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert len(losses) == 12  # logging_steps 1
    # the random tiny model's small LM head caps what it can learn (its loss starts at
    # ln(vocab)); it must still move clearly down on the two examples it sees
    assert losses[-1] < losses[0] - 0.2
    assert "eval_loss" in rows[-1] and "eval_mean_token_accuracy" in rows[-1]
    adapter = tmp_path / "adapter"
    assert json.loads((adapter / "finetune.json").read_text())["trainer"] == "cached"
    model, tok = hf.load_model(str(tiny_model_dir()), adapter=str(adapter))
    names = [n for n, _ in model.named_parameters() if "lora_A" in n]
    assert names and all(".layers.1." in n for n in names)  # only the adapted layer
    # the adapter, run in the whole model (not the cached path), lowers the loss it trained on
    from dagcraft.finetune.cached import encode

    rec = ds.read_jsonl(tmp_path / "data" / "train.jsonl")[0]
    ids, start = encode(tok, rec["messages"], cfg.max_length)
    labels = torch.tensor([[-100] * start + ids[start:]])
    with torch.no_grad():
        tuned = float(model(input_ids=torch.tensor([ids]), labels=labels).loss)
        with model.disable_adapter():
            base = float(model(input_ids=torch.tensor([ids]), labels=labels).loss)
    assert tuned < base - 0.2
    state = prompts.PromptState(spec.bits(["wood"]), (0, 1), (Trigger.SUCCESS, Trigger.NONE))
    msgs = prompts.messages(spec, state, reflection=False, stale_steps=150)
    text = hf.ConstrainedDecoder(model, tok).render(msgs, reply_segments(spec, reflection=False))
    assert json.loads(text)["agent_0_option"] in {o.name for o in spec.options}


def test_cached_trainer_rejects_layers_outside_the_model(tmp_path):
    from dagcraft.finetune.train import train

    with pytest.raises(ValueError, match="outside the model"):
        train(_tiny_cfg(tmp_path, trainer="cached", layers_to_transform=[5]), progress=False)
