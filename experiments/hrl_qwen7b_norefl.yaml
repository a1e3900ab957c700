# HRL Meta-Controller with an LLM commander: qwen2.5:7b base via Ollama, reflection off.
# Thesis: the No-LoRA columns of Tables 8 and 9 (Figures 22-26). Budget: the thesis's 2,000 updates were
# ~65.5M steps; the oracle reaches 90% Gold in ~2M here, so 10M leaves room for a slower commander.
name: hrl_qwen7b_norefl
description: HRL, qwen2.5:7b base via Ollama, reflection off
thesis: Tables 8, 9 (the No-LoRA columns); Figures 22-26
base: configs/hrl_oracle.yaml
overrides:
  stop_at_goal_rate: null
  hrl:
    reflection: false
  commander:
    backend: ollama
    model: qwen2.5:7b
    adapter: null
seeds: [0, 1, 2]
run: in-process
budget: 10000000
needs: [ollama, 7b-model, gpu]
