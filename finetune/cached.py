"""LoRA training with the frozen layers cached: the CPU trainer (``trainer: cached``).

When LoRA adapts only the top decoder layers (``layers_to_transform``), everything below the
lowest adapted layer is frozen and has no dropout, so its output for a given example never
changes during training. This trainer computes that output (the hidden states entering the
lowest adapted layer) **once per distinct example**, keeps it in memory, and then trains by
running only the adapted layers, the final norm and the LM head, and the LM head only at the
reply positions. The loss is the same response-only cross-entropy as the TRL path
(``train.py``): prompt tokens carry no loss, the reply and its end-of-turn tokens do; summed
over the reply tokens of a gradient-accumulation group and divided by their count, as
transformers does. ``tests/test_finetune.py`` checks that this loss equals a full forward pass
of the PEFT model with a non-zero adapter.

Why: on the 2-core CPU machine one TRL step of SmolLM2-135M on a ~650-token example takes
~2.9 s (a full 30-layer forward, the backward through the top layers, and the 49k-word LM head
at every position); a pass here takes ~0.9 s with the top 8 layers adapted (bf16 autocast),
after a ~0.6 s cache pass per distinct example (docs/benchmarks.md): about 3x more examples
seen in the same hour.

What it does not do: it is single-device and batch 1 per forward pass (padding would waste
what it saves on CPU), it needs a decoder with the usual ``model.model.{embed_tokens, layers,
rotary_emb, norm}`` layout (Llama, Qwen2, Mistral, SmolLM2), and the 8-bit optimizers fall
back to torch AdamW. The adapter it saves is an ordinary PEFT adapter, the same format as the
TRL path's: the commander's hf backend, ``finetune eval`` and ``finetune export`` read it.
"""

from __future__ import annotations

import json
import logging
import math
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from dagcraft.finetune.config import FinetuneConfig
from dagcraft.finetune.dataset import read_jsonl

log = logging.getLogger("dagcraft.finetune")


@dataclass
class Example:
    """One tokenized conversation and its cached frozen-layer output."""

    ids: object  # LongTensor [T]: the whole conversation in the chat template
    start: int  # index of the first reply token
    hidden: object  # Tensor [1, T, H]: the input of the lowest adapted layer


def encode(tok, messages: list[dict], max_length: int) -> tuple[list[int], int]:
    """(token ids of the conversation, index of the first reply token), as the TRL path and
    ``finetune eval`` tokenize it: the chat template with and without the reply."""
    prompt = list(tok.apply_chat_template(messages[:-1], tokenize=True, add_generation_prompt=True)
                  ["input_ids"])  # fmt: skip
    full = list(tok.apply_chat_template(messages, tokenize=True)["input_ids"])
    if full[: len(prompt)] != prompt:
        raise ValueError("the chat template does not extend the prompt with the reply")
    if len(full) > max_length:
        if len(prompt) >= max_length:
            raise ValueError(f"a prompt of {len(prompt)} tokens leaves no room under "
                             f"max_length {max_length}")  # fmt: skip
        full = full[:max_length]
    return full, len(prompt)


def cache_layer(cfg: FinetuneConfig, n_layers: int) -> int:
    """The lowest adapted layer: its input is what gets cached (0 = the embeddings)."""
    layers = cfg.layers_to_transform or [0]
    if min(layers) < 0 or max(layers) >= n_layers:
        raise ValueError(f"layers_to_transform {layers} is outside the model's {n_layers} layers")
    return min(layers)


class TopLayers:
    """The decoder split at layer ``k``: ``bottom`` (frozen, run once per example) and ``top``
    (the adapted layers + norm + LM head, run every step)."""

    def __init__(self, peft_model, k: int):
        causal = peft_model.get_base_model()
        self.inner = causal.model
        self.lm_head = causal.lm_head
        self.k = k
        for part in ("embed_tokens", "layers", "rotary_emb", "norm"):
            if not hasattr(self.inner, part):
                raise TypeError(f"trainer: cached needs a decoder with model.{part} "
                                f"({type(causal).__name__} has none); use trainer: trl")  # fmt: skip

    def _run(self, h, layers, n: int):
        import torch

        pos = torch.arange(n, device=h.device)[None]
        pe = self.inner.rotary_emb(h, pos)
        for layer in layers:
            # attention_mask=None: one unpadded sequence, so attention is plain causal
            h = layer(h, attention_mask=None, position_ids=pos, position_embeddings=pe)
            if isinstance(h, tuple):
                h = h[0]
        return h

    def bottom(self, ids):
        """The hidden states entering layer k (no gradient)."""
        import torch

        with torch.no_grad():
            h = self.inner.embed_tokens(ids[None])
            return self._run(h, self.inner.layers[: self.k], ids.shape[0])

    def reply_logits(self, ex: Example):
        """Logits predicting the reply tokens (positions start-1 .. T-2), with gradient."""
        h = self._run(ex.hidden, self.inner.layers[self.k :], ex.ids.shape[0])
        h = self.inner.norm(h[:, ex.start - 1 : -1])
        return self.lm_head(h)[0].float()


def _examples(path: Path, limit: int | None) -> list[dict]:
    rows = list(read_jsonl(path))
    return rows[:limit] if limit else rows


def build_cache(top: TopLayers, tok, rows: list[dict], cfg: FinetuneConfig, autocast, dtype, *,
                progress: bool, what: str) -> list[Example]:  # fmt: skip
    """One Example per row; identical conversations (the 2x duplication) share one cache."""
    import torch
    from tqdm.auto import tqdm

    by_text: dict[str, Example] = {}
    out = []
    for r in tqdm(rows, desc=f"caching {what}", disable=not progress, unit="ex"):
        key = json.dumps(r["messages"], sort_keys=True)
        if key not in by_text:
            ids, start = encode(tok, r["messages"], cfg.max_length)
            t = torch.tensor(ids)
            with autocast():
                h = top.bottom(t)
            by_text[key] = Example(t, start, h.to(dtype))
        out.append(by_text[key])
    return out


def _scores(top: TopLayers, ex: Example, autocast):
    import torch

    with autocast():
        logits = top.reply_logits(ex)
    target = ex.ids[ex.start :]
    ce = torch.nn.functional.cross_entropy(logits, target, reduction="sum")
    correct = int((logits.detach().argmax(-1) == target).sum())
    return ce, correct, int(target.numel())


def evaluate_cached(top: TopLayers, examples: list[Example], autocast) -> dict:
    """Eval loss (mean reply-token cross-entropy) and mean token accuracy, no gradient."""
    import torch

    ce = correct = n = 0
    with torch.no_grad():
        for ex in examples:
            c, k, m = _scores(top, ex, autocast)
            ce, correct, n = ce + float(c), correct + k, n + m
    return {"eval_loss": ce / max(n, 1), "eval_mean_token_accuracy": correct / max(n, 1)}


def _autocast(cfg: FinetuneConfig):
    """bf16 autocast on a CPU with native bf16 (AVX-512 BF16 / AMX) when cfg.bf16; else none."""
    import contextlib

    import torch

    from dagcraft.services.learner.mappo import native_bf16

    if cfg.bf16 and native_bf16():
        return lambda: torch.autocast("cpu", dtype=torch.bfloat16), torch.bfloat16
    if cfg.bf16:
        log.warning("bf16 was asked but this CPU has no native bf16: training in float32")
    return contextlib.nullcontext, torch.float32


def train_cached(cfg: FinetuneConfig, data_dir: Path, *, progress: bool = True) -> dict:
    """Train with the frozen-layer cache; save the adapter; return the final metrics (the
    same keys as ``train.train``, plus the cache's size and time)."""
    import torch
    from peft import get_peft_model
    from torch.utils.tensorboard import SummaryWriter
    from tqdm.auto import tqdm
    from transformers import get_scheduler

    from dagcraft.finetune.train import ADAPTER_META, load_base, lora_config

    t0 = time.perf_counter()
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    if torch.cuda.is_available():
        log.info("trainer: cached runs on the CPU; use trainer: trl on a GPU")
    model, tok, quantized = load_base(cfg, "cpu")
    k = cache_layer(cfg, model.config.num_hidden_layers)
    torch.manual_seed(cfg.seed)
    pm = get_peft_model(model, lora_config(cfg))
    top = TopLayers(pm, k)
    autocast, dtype = _autocast(cfg)

    pm.eval()
    tc = time.perf_counter()
    train_rows = _examples(data_dir / "train.jsonl", cfg.train_limit)
    val_rows = _examples(data_dir / "val.jsonl", cfg.eval_limit)
    train_ex = build_cache(
        top, tok, train_rows, cfg, autocast, dtype, progress=progress, what="train"
    )
    val_ex = build_cache(top, tok, val_rows, cfg, autocast, dtype, progress=progress, what="eval")
    cache_s = time.perf_counter() - tc
    unique = list({id(e): e for e in train_ex}.values())  # duplicates share one Example
    distinct = len(unique)
    mib = sum(e.hidden.numel() * e.hidden.element_size() for e in unique) / 2**20
    log.info("cached layer %d input of %d training examples (%d distinct, %.0f MiB) and %d eval "
             "in %.0f s", top.k, len(train_ex), distinct, mib, len(val_ex), cache_s)  # fmt: skip

    accum = cfg.gradient_accumulation_steps * cfg.per_device_train_batch_size
    per_epoch = math.ceil(len(train_ex) / accum)
    steps = cfg.max_steps if cfg.max_steps > 0 else math.ceil(cfg.num_train_epochs * per_epoch)
    params = [p for p in pm.parameters() if p.requires_grad]
    if cfg.optim == "sgd":
        opt = torch.optim.SGD(params, lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    else:
        if cfg.optim not in ("adamw_torch", "adamw_torch_fused"):
            log.info("optimizer %s: trainer: cached uses torch AdamW", cfg.optim)
        opt = torch.optim.AdamW(params, lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    sched = get_scheduler(cfg.lr_scheduler_type, opt,
                          num_warmup_steps=int(cfg.warmup_ratio * steps),
                          num_training_steps=steps)  # fmt: skip

    out_dir = cfg.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    tb = SummaryWriter(str(out_dir / "tensorboard"))
    log_path = out_dir / "log.jsonl"
    log_path.write_text("", encoding="utf-8")

    def emit(row: dict, step: int) -> None:
        row = {"step": step, "wall_s": round(time.perf_counter() - t0, 1)} | row
        with log_path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
        for k, v in row.items():
            if k not in ("step", "wall_s") and isinstance(v, (int, float)):
                tag = f"eval/{k[5:]}" if k.startswith("eval_") else f"train/{k}"
                tb.add_scalar(tag, v, step)
        if not progress:
            log.info("%s", row)

    rng = random.Random(cfg.seed)
    order: list[int] = []
    history: list[dict] = []
    window = {"ce": 0.0, "correct": 0, "n": 0, "grad": 0.0, "steps": 0}
    pm.train()
    tt = time.perf_counter()
    bar = tqdm(range(1, steps + 1), desc="training", disable=not progress, unit="step")
    for step in bar:
        group = []
        for _ in range(accum):
            if not order:
                order = list(range(len(train_ex)))
                rng.shuffle(order)
            group.append(train_ex[order.pop()])
        n_tokens = sum(int(e.ids.shape[0]) - e.start for e in group)
        for ex in group:
            ce, correct, n = _scores(top, ex, autocast)
            (ce / n_tokens).backward()
            window["ce"] += float(ce.detach())
            window["correct"] += correct
            window["n"] += n
        grad = torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        opt.step()
        sched.step()
        opt.zero_grad(set_to_none=True)
        window["grad"] += float(grad)
        window["steps"] += 1
        if step % cfg.logging_steps == 0 or step == steps:
            row = {
                "loss": window["ce"] / max(window["n"], 1),
                "grad_norm": window["grad"] / window["steps"],
                "learning_rate": sched.get_last_lr()[0],
                "mean_token_accuracy": window["correct"] / max(window["n"], 1),
                "epoch": step * accum / len(train_ex),
            }
            history.append(row)
            emit(row, step)
            bar.set_postfix(loss=f"{row['loss']:.3f}", acc=f"{row['mean_token_accuracy']:.3f}")
            window = {"ce": 0.0, "correct": 0, "n": 0, "grad": 0.0, "steps": 0}
        if cfg.eval_steps and step % cfg.eval_steps == 0 and step != steps:
            pm.eval()
            emit(evaluate_cached(top, val_ex, autocast), step)
            pm.train()
        if cfg.save_steps and step % cfg.save_steps == 0 and step != steps:
            pm.save_pretrained(str(out_dir / "trainer" / f"checkpoint-{step}"))
    bar.close()
    train_s = time.perf_counter() - tt

    adapter = out_dir / "adapter"
    pm.save_pretrained(str(adapter))  # before the eval: a late failure keeps the adapter
    pm.eval()
    metrics = evaluate_cached(top, val_ex, autocast)
    emit(metrics, steps)
    tb.close()
    losses = [r["loss"] for r in history]
    result = {
        "name": cfg.name,
        "base_model": cfg.base_model,
        "trainer": "cached",
        "quantized_4bit": quantized,
        "device": "cpu",
        "train_examples": len(train_ex),
        "distinct_train_examples": distinct,
        "cached_layer": top.k,
        "cache_mib": round(mib, 1),
        "cache_s": round(cache_s, 1),
        "steps": steps,
        "train_wall_s": round(time.perf_counter() - t0, 1),
        "train_loop_s": round(train_s, 1),
        "s_per_step": round(train_s / max(steps, 1), 3),
        "train_loss_mean": round(sum(losses) / len(losses), 4) if losses else None,
        "first_logged_loss": losses[0] if losses else None,
        "last_logged_loss": losses[-1] if losses else None,
        "last_logged_token_accuracy": history[-1]["mean_token_accuracy"] if history else None,
        "eval_loss": metrics["eval_loss"],
        "eval_mean_token_accuracy": metrics["eval_mean_token_accuracy"],
        "adapter": str(adapter),
        "config": asdict(cfg),
    }
    (adapter / ADAPTER_META).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return result
