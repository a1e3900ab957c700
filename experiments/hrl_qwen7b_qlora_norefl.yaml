# HRL Meta-Controller with an LLM commander: Qwen2.5-7B-Instruct + QLoRA adapter (4-bit NF4), reflection off.
# Thesis: the QLoRA columns of Tables 8 and 9 (Figures 22-26). Budget: the thesis's 2,000 updates were
# ~65.5M steps; the oracle reaches 90% Gold in ~2M here, so 10M leaves room for a slower commander.
name: hrl_qwen7b_qlora_norefl
description: HRL, Qwen2.5-7B-Instruct + QLoRA adapter (4-bit NF4), reflection off
thesis: Tables 8, 9 (the QLoRA columns); Figures 22-26
base: configs/hrl_oracle.yaml
overrides:
  stop_at_goal_rate: null
  hrl:
    reflection: false
  commander:
    backend: hf
    model: Qwen/Qwen2.5-7B-Instruct
    adapter: runs/finetune/qwen2.5-7b-qlora/adapter
seeds: [0, 1, 2]
run: in-process
budget: 10000000
needs: [gpu, 7b-model, adapter]
