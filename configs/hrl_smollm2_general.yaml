# HRL (the Meta-Controller) with the commander fine-tuned across worlds: SmolLM2-135M-Instruct
# + the LoRA adapter of finetune/configs/smollm2-general.yaml (finetune/adapters/smollm2-general),
# for the worlds it never saw (its held-out worlds, the thesis world). The adapter writes the
# `named` DAG checklist first (up to ~200 tokens on its data), so the reasoning budget is 320,
# as `finetune eval` uses across worlds; one torch thread each (the LLM shares 2 cores).
name: hrl_smollm2_general
mode: hrl
num_envs: 128
num_steps: 128
total_steps: 10000000
hrl:
  reflection: true
ppo:
  torch_threads: 1
commander:
  backend: hf
  model: smollm2
  adapter: finetune/adapters/smollm2-general
  reasoning_tokens: 320
  timeout_s: 120
  fallback: previous
