"""A tiny random chat model built in code: a 2-layer Qwen2 with a byte-level BPE tokenizer
trained on the world's own prompt vocabulary and a ChatML template.

It is for tests and the ``tiny`` fine-tuning preset: it runs generate() and SFT steps on CPU in
seconds, and exercises the same loading, constrained decoding, LoRA and export code as a real
model. It knows nothing; its replies are random (constrained decoding still makes them parse).
"""

from __future__ import annotations

from pathlib import Path

# The ChatML template of Qwen2.5 / SmolLM2, with TRL's {% generation %} markers around the
# assistant turn so assistant-only loss masking works with a messages dataset.
CHATML_TEMPLATE = (
    "{% for message in messages %}"
    "{% if message['role'] == 'assistant' %}"
    "{{ '<|im_start|>assistant\n' }}{% generation %}{{ message['content'] + '<|im_end|>' }}{% endgeneration %}{{ '\n' }}"
    "{% else %}"
    "{{ '<|im_start|>' + message['role'] + '\n' + message['content'] + '<|im_end|>' + '\n' }}"
    "{% endif %}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}"
)


def corpus(world: str | None = None) -> list[str]:
    """Text to train the tokenizer on: every prompt part the commander can send."""
    from dagcraft.contracts import Trigger
    from dagcraft.services.commander import prompts
    from dagcraft.world import load_world

    spec = load_world(world)
    out = [prompts.system_prompt(spec)]
    for bits in range(0, 1 << len(spec.items), 7):
        opts = spec.initial_option_indices
        for trig in (
            (Trigger.SUCCESS,) + (Trigger.NONE,) * (spec.n_agents - 1),
            (Trigger.STALE,) * spec.n_agents,
        ):
            st = prompts.PromptState(bits, opts, trig)
            out.append(prompts.user_prompt(spec, st, reflection=True, stale_steps=150))
    out.append(prompts.reply_text(spec, opts, dag_check="wood and stone first", reflection="x"))
    return out


def build_tiny_model(out_dir: str | Path, *, world: str | None = None, seed: int = 0,
                     hidden: int = 64, layers: int = 2, vocab: int = 512) -> Path:  # fmt: skip
    """Write a tiny random Qwen2 chat model + tokenizer to ``out_dir`` (transformers format)."""
    import torch
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen2Config, Qwen2ForCausalLM

    out = Path(out_dir)
    specials = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
    tk = Tokenizer(models.BPE())
    tk.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tk.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab, special_tokens=specials,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )  # fmt: skip
    tk.train_from_iterator(corpus(world), trainer)
    tok = PreTrainedTokenizerFast(
        tokenizer_object=tk, eos_token="<|im_end|>", pad_token="<|endoftext|>",
        bos_token=None, unk_token=None,
    )  # fmt: skip
    tok.chat_template = CHATML_TEMPLATE
    torch.manual_seed(seed)
    cfg = Qwen2Config(
        vocab_size=len(tok), hidden_size=hidden, intermediate_size=hidden * 2,
        num_hidden_layers=layers, num_attention_heads=4, num_key_value_heads=2,
        max_position_embeddings=2048, tie_word_embeddings=True,
        eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id,
    )  # fmt: skip
    model = Qwen2ForCausalLM(cfg)
    model.save_pretrained(out)
    tok.save_pretrained(out)
    return out
