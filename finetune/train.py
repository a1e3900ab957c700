"""LoRA / QLoRA supervised fine-tuning of the commander (thesis 6.9.3, Table 6) with TRL + PEFT.

**Response-only loss.** Each dataset conversation (system, user, assistant) is handed to TRL as a
*conversational prompt-completion* pair: the prompt is the system and user turns, the completion
the assistant turn. TRL renders both with the model's own chat template and marks the completion
tokens; its collator labels every other token -100, so the cross-entropy (and the mean token
accuracy) covers only the assistant's JSON and its end-of-turn token. We chose this over
``assistant_only_loss`` because it needs no ``{% generation %}`` markers in the template:
SmolLM2's and Qwen2.5's stock templates work as they are. ``tests/test_finetune.py`` checks the
labels against the reply text token for token.

**4-bit.** ``load_in_4bit`` asks bitsandbytes for NF4 weights. Where it cannot run (no
bitsandbytes, or its kernels fail on this device) the run says so in plain words and proceeds
with the base model unquantized (float32 on CPU): plain LoRA, same adapter format, more memory.
The same goes for the paged 8-bit optimizer (falls back to torch AdamW) and for bf16 (off where
the device lacks it).

Outputs under ``output_dir``: ``adapter/`` (PEFT safetensors + ``finetune.json`` saying which base
it belongs to), ``log.jsonl`` (every logged step: loss, learning rate, mean token accuracy, eval
loss), ``tensorboard/`` events, ``metrics.json`` (final eval and wall time).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict
from pathlib import Path

from dagcraft.finetune.config import TINY, FinetuneConfig
from dagcraft.finetune.dataset import DatasetConfig, make_dataset, read_jsonl

log = logging.getLogger("dagcraft.finetune")

ADAPTER_META = "finetune.json"
"""Written beside the adapter: its base model name (as the config gave it) and the run's figures."""


# ---- the base model -------------------------------------------------------------------------------


def tiny_model_dir() -> Path:
    """The tiny random model (built once into the dagcraft cache; same seed, same model)."""
    from dagcraft.finetune.tiny import build_tiny_model
    from dagcraft.services.commander.hf import cache_dir

    out = cache_dir() / "tiny-qwen2"
    if not (out / "config.json").exists():
        tmp = out.with_name(out.name + f".tmp{time.time_ns()}")
        build_tiny_model(tmp)
        if not (out / "config.json").exists():
            tmp.rename(out)
    return out


def resolve_base(name: str) -> str:
    """'smollm2' -> the converted SmolLM2 copy, 'tiny' -> the tiny model, else as given."""
    from dagcraft.services.commander.hf import resolve_model

    return str(tiny_model_dir()) if name == TINY else resolve_model(name)


def four_bit_support(device: str) -> tuple[bool, str]:
    """Whether bitsandbytes can quantize to NF4 here, and why not: a real probe, not a guess
    (bitsandbytes 0.50 ships CPU kernels, older builds are CUDA-only)."""
    try:
        import bitsandbytes.functional as bnbf
        import torch
    except Exception as exc:  # ImportError, or a broken native library
        return False, f"bitsandbytes does not import ({exc.__class__.__name__}: {exc})"
    try:
        w = torch.randn(64, 64, device=device, dtype=torch.bfloat16)
        q, state = bnbf.quantize_4bit(w, quant_type="nf4", compress_statistics=True)
        back = bnbf.dequantize_4bit(q, state)
        if not torch.isfinite(back).all():
            return False, "bitsandbytes NF4 round trip gave non-finite values"
    except Exception as exc:
        return False, f"bitsandbytes NF4 kernels fail on {device} ({exc.__class__.__name__}: {exc})"
    return True, f"bitsandbytes NF4 works on {device}"


def load_base(cfg: FinetuneConfig, device: str):
    """(model, tokenizer, quantized): the base model for training, 4-bit when asked and able."""
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer, BitsAndBytesConfig

    path = resolve_base(cfg.base_model)
    tok = AutoTokenizer.from_pretrained(path)
    kwargs: dict = {"dtype": torch.float32}
    quantized = False
    if cfg.load_in_4bit:
        ok, why = four_bit_support(device)
        if ok:
            compute = getattr(torch, cfg.bnb_4bit_compute_dtype)
            kwargs = {
                "quantization_config": BitsAndBytesConfig(
                    load_in_4bit=True,
                    bnb_4bit_quant_type=cfg.bnb_4bit_quant_type,
                    bnb_4bit_use_double_quant=cfg.bnb_4bit_use_double_quant,
                    bnb_4bit_compute_dtype=compute,
                ),
                "dtype": compute,
            }
            quantized = True
            log.info("4-bit: %s; loading %s as %s (double quant %s, compute %s)", why,
                     cfg.base_model, cfg.bnb_4bit_quant_type, cfg.bnb_4bit_use_double_quant,
                     cfg.bnb_4bit_compute_dtype)  # fmt: skip
        else:
            log.warning(
                "4-bit loading was asked (load_in_4bit: true) but this machine cannot: %s. "
                "Proceeding WITHOUT quantization: the base model is loaded in float32 and "
                "trained with plain LoRA (same adapter format, about 4x the memory of NF4).",
                why,
            )
    if device == "cuda" and not quantized:
        kwargs["dtype"] = torch.bfloat16 if cfg.bf16 else torch.float32
    model = AutoModelForCausalLM.from_pretrained(path, **kwargs)
    if not quantized:
        model.to(device)
    return model, tok, quantized


# ---- data -----------------------------------------------------------------------------------------


def prompt_completion(record: dict) -> dict:
    """A dataset line -> TRL's conversational prompt-completion pair (system + user / assistant)."""
    msgs = record["messages"]
    if not msgs or msgs[-1]["role"] != "assistant":
        raise ValueError("each example must end with the assistant turn")
    return {"prompt": msgs[:-1], "completion": msgs[-1:]}


def dataset_dir(cfg: FinetuneConfig) -> Path:
    """The dataset folder, built here (deterministically) when the config names none."""
    if cfg.dataset_dir:
        d = Path(cfg.dataset_dir)
        for f in ("train.jsonl", "val.jsonl"):
            if not (d / f).exists():
                raise FileNotFoundError(
                    f"{d / f} is missing: run `dagcraft finetune dataset --out {d}` first"
                )
        return d
    d = cfg.out_dir / "data"
    stats = d / "stats.json"
    have = json.loads(stats.read_text(encoding="utf-8")).get("config") if stats.exists() else None
    if cfg.across_worlds:  # the dataset across worlds (finetune/multiworld.py)
        from dagcraft.finetune.multiworld import make_world_dataset

        wcfg = cfg.worlds_config()
        if not (d / "train.jsonl").exists() or have != {"worlds_config": asdict(wcfg)}:
            if have is not None:
                log.info("rebuilding %s: its dataset settings differ from the config's", d)
            make_world_dataset(d, wcfg)
        return d
    want = DatasetConfig(n=cfg.dataset_n, seed=cfg.dataset_seed, dag_check=cfg.dataset_dag_check)
    if not (d / "train.jsonl").exists() or have != asdict(want):
        if have is not None:
            log.info("rebuilding %s: its dataset settings differ from the config's", d)
        make_dataset(cfg.world, d, want)
    return d


def load_splits(cfg: FinetuneConfig):
    """(train, val) as ``datasets.Dataset`` of prompt-completion pairs."""
    from datasets import Dataset

    d = dataset_dir(cfg)
    train = [prompt_completion(r) for r in read_jsonl(d / "train.jsonl")]
    val = [prompt_completion(r) for r in read_jsonl(d / "val.jsonl")]
    if cfg.train_limit:
        train = train[: cfg.train_limit]
    if cfg.eval_limit:
        val = val[: cfg.eval_limit]
    return Dataset.from_list(train), Dataset.from_list(val)


# ---- the trainer ----------------------------------------------------------------------------------


def _device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _optimizer(cfg: FinetuneConfig, device: str) -> str:
    if "8bit" in cfg.optim:
        try:
            import bitsandbytes  # noqa: F401
        except Exception as exc:
            log.warning("optimizer %s needs bitsandbytes (%s): using adamw_torch", cfg.optim, exc)
            return "adamw_torch"
        if device == "cpu" and cfg.optim.startswith("paged_"):
            log.info("optimizer %s: paging needs CUDA; bitsandbytes runs it non-paged on CPU",
                     cfg.optim)  # fmt: skip
    return cfg.optim


def lora_config(cfg: FinetuneConfig):
    """The PEFT LoraConfig of a fine-tuning config (both trainers)."""
    from peft import LoraConfig

    return LoraConfig(
        r=cfg.lora_r, lora_alpha=cfg.lora_alpha, lora_dropout=cfg.lora_dropout,
        target_modules=list(cfg.target_modules), layers_to_transform=cfg.layers_to_transform,
        task_type="CAUSAL_LM", bias="none",
    )  # fmt: skip


def build_trainer(cfg: FinetuneConfig, *, progress: bool = True):
    """The TRL SFTTrainer with the LoRA model, data and callbacks (not yet trained)."""
    import torch
    from peft import prepare_model_for_kbit_training
    from transformers import TrainerCallback
    from transformers.integrations import TensorBoardCallback
    from trl import SFTConfig, SFTTrainer

    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    device = _device()
    bf16 = cfg.bf16
    if bf16 and not (device == "cuda" and torch.cuda.is_bf16_supported()):
        log.warning("bf16 was asked but %s has no bf16 training support: using float32", device)
        bf16 = False
    model, tok, quantized = load_base(cfg, device)
    if quantized:
        model = prepare_model_for_kbit_training(
            model, use_gradient_checkpointing=cfg.gradient_checkpointing
        )
    train, val = load_splits(cfg)
    out = cfg.out_dir
    out.mkdir(parents=True, exist_ok=True)
    lora = lora_config(cfg)
    args = SFTConfig(
        output_dir=str(out / "trainer"),
        num_train_epochs=cfg.num_train_epochs,
        max_steps=cfg.max_steps,
        per_device_train_batch_size=cfg.per_device_train_batch_size,
        per_device_eval_batch_size=cfg.per_device_eval_batch_size,
        gradient_accumulation_steps=cfg.gradient_accumulation_steps,
        learning_rate=cfg.learning_rate,
        lr_scheduler_type=cfg.lr_scheduler_type,
        warmup_steps=cfg.warmup_ratio,  # transformers 5: a float in [0, 1) is a ratio
        optim=_optimizer(cfg, device),
        weight_decay=cfg.weight_decay,
        max_grad_norm=cfg.max_grad_norm,
        max_length=cfg.max_length,
        completion_only_loss=True,
        gradient_checkpointing=cfg.gradient_checkpointing,
        gradient_checkpointing_kwargs={"use_reentrant": False}
        if cfg.gradient_checkpointing
        else None,
        bf16=bf16,
        use_cpu=device == "cpu",
        logging_steps=cfg.logging_steps,
        eval_strategy="steps" if cfg.eval_steps else "no",
        eval_steps=cfg.eval_steps,
        save_strategy="steps" if cfg.save_steps else "no",
        save_steps=cfg.save_steps or 500,
        save_only_model=True,
        report_to="none",  # TensorBoard is added below with an explicit folder
        seed=cfg.seed,
        disable_tqdm=not progress,
        dataloader_num_workers=0,
    )
    from torch.utils.tensorboard import SummaryWriter

    trainer = SFTTrainer(
        model=model,
        args=args,
        train_dataset=train,
        eval_dataset=val,
        processing_class=tok,
        peft_config=lora,
        callbacks=[TensorBoardCallback(tb_writer=SummaryWriter(str(out / "tensorboard")))],
    )

    class JsonLog(TrainerCallback):
        """Every logged dict (loss, lr, mean token accuracy, eval loss) as one JSON line."""

        def __init__(self, path: Path):
            self.path = path
            path.write_text("", encoding="utf-8")
            self.t0 = time.perf_counter()

        def on_log(self, args, state, control, logs=None, **kwargs):
            row = {"step": state.global_step, "wall_s": round(time.perf_counter() - self.t0, 1)}
            with self.path.open("a", encoding="utf-8") as f:
                f.write(json.dumps(row | dict(logs or {})) + "\n")
            if not progress:
                log.info("%s", row | dict(logs or {}))

    trainer.add_callback(JsonLog(out / "log.jsonl"))
    trainer.dagcraft_quantized = quantized
    return trainer


def train(cfg: FinetuneConfig, *, progress: bool = True) -> dict:
    """Train, evaluate once at the end, save the adapter; returns the final metrics."""
    if cfg.trainer == "cached":
        from dagcraft.finetune.cached import train_cached

        return train_cached(cfg, dataset_dir(cfg), progress=progress)
    t0 = time.perf_counter()
    trainer = build_trainer(cfg, progress=progress)
    n_train = len(trainer.train_dataset)
    log.info("training %s on %d examples (%d eval) -> %s", cfg.base_model, n_train,
             len(trainer.eval_dataset), cfg.out_dir)  # fmt: skip
    result = trainer.train()
    train_s = time.perf_counter() - t0
    adapter = cfg.out_dir / "adapter"
    trainer.save_model(str(adapter))  # before the eval: a late failure keeps the adapter
    metrics = trainer.evaluate()
    history = [r for r in trainer.state.log_history if "loss" in r]
    out = {
        "name": cfg.name,
        "base_model": cfg.base_model,
        "trainer": "trl",
        "quantized_4bit": trainer.dagcraft_quantized,
        "device": _device(),
        "train_examples": n_train,
        "steps": trainer.state.global_step,
        "train_wall_s": round(train_s, 1),
        "train_loss_mean": round(result.training_loss, 4),
        "first_logged_loss": history[0]["loss"] if history else None,
        "last_logged_loss": history[-1]["loss"] if history else None,
        "last_logged_token_accuracy": history[-1].get("mean_token_accuracy") if history else None,
        "eval_loss": metrics.get("eval_loss"),
        "eval_mean_token_accuracy": metrics.get("eval_mean_token_accuracy"),
        "adapter": str(adapter),
        "config": asdict(cfg),
    }
    (adapter / ADAPTER_META).write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    (cfg.out_dir / "metrics.json").write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    return out
