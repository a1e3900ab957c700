"""Merging an adapter into its base model and writing an Ollama Modelfile (thesis 6.9.4).

Why merge: Ollama imports safetensors LoRA adapters only for a few architectures (not Qwen2), so
the portable route is one full model directory with the LoRA deltas folded into the weights
(PEFT ``merge_and_unload``). The merge needs the base in floating point (merging into 4-bit
weights would round the deltas away), so the base is loaded unquantized here whatever the
training used.

The directory holds the merged transformers model (safetensors), its tokenizer and a
``Modelfile`` whose ``FROM .`` is the directory itself, with the ChatML template the model was
trained on and greedy decoding (the commander wants the argmax reply)::

    cd OUT && ollama create dagcraft-commander -f Modelfile && ollama run dagcraft-commander
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from dagcraft.finetune.evaluate import adapter_meta
from dagcraft.finetune.train import resolve_base

log = logging.getLogger("dagcraft.finetune")

# Ollama's Go template for ChatML (system, user and assistant turns, then the generation prompt):
# the same text the Hugging Face chat template renders.
OLLAMA_CHATML = (
    "{{- range .Messages }}<|im_start|>{{ .Role }}\n"
    "{{ .Content }}<|im_end|>\n"
    "{{ end }}<|im_start|>assistant\n"
)


def modelfile_text(*, source: str = ".", num_ctx: int = 2048) -> str:
    """An Ollama Modelfile importing the safetensors directory ``source`` (relative to the
    Modelfile) with the ChatML template and stop tokens."""
    return "\n".join(
        [
            "# dagcraft commander: the base model with the fine-tuned LoRA adapter merged in.",
            "# ollama create dagcraft-commander -f Modelfile   (run in this directory)",
            f"FROM {source}",
            f'TEMPLATE """{OLLAMA_CHATML}"""',
            'PARAMETER stop "<|im_end|>"',
            'PARAMETER stop "<|im_start|>"',
            "PARAMETER temperature 0",
            f"PARAMETER num_ctx {num_ctx}",
            "",
        ]
    )


def export(adapter: str | Path, out: str | Path, *, base: str | None = None,
           dtype: str = "float32") -> dict:  # fmt: skip
    """Merge ``adapter`` into its base (the one it was trained on unless ``base`` is given) and
    write the model, tokenizer and Modelfile to ``out``; returns what was written."""
    import torch
    from peft import PeftModel
    from transformers import AutoModelForCausalLM, AutoTokenizer

    meta = adapter_meta(adapter)
    base = base or meta.get("base_model") or "smollm2"
    path = resolve_base(base)
    tok = AutoTokenizer.from_pretrained(path)
    model = AutoModelForCausalLM.from_pretrained(path, dtype=getattr(torch, dtype))
    merged = PeftModel.from_pretrained(model, str(adapter)).merge_and_unload()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    merged.save_pretrained(out, safe_serialization=True)
    tok.save_pretrained(out)
    (out / "Modelfile").write_text(modelfile_text(), encoding="utf-8")
    info = {
        "base_model": base,
        "adapter": str(adapter),
        "out": str(out),
        "dtype": dtype,
        "files": sorted(p.name for p in out.iterdir()),
        "size_mb": round(sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2**20, 1),
    }
    (out / "export.json").write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
    log.info("merged %s into %s -> %s (%.0f MB); serve: cd %s && ollama create "
             "dagcraft-commander -f Modelfile", adapter, base, out, info["size_mb"], out)  # fmt: skip
    return info
