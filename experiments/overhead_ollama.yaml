# Overhead (thesis 7.4.2): the same fixed budget of 128 updates (128 x 128 x 128 = 2,097,152 env
# steps) with every service a process over Zenoh; compare the recorded wall time (TrainingStats.wall_s
# and the recording's time range). Commander: local qwen2.5:7b via Ollama.
name: overhead_ollama
description: Overhead, HRL 128 updates as services, local qwen2.5:7b via Ollama
thesis: 7.4.2 (8.30 h programmed, 12.27 h cloud API, 7.78 h local Qwen)
base: configs/hrl_oracle.yaml
overrides:
  stop_at_goal_rate: null
  commander:
    backend: ollama
    model: qwen2.5:7b
    host: http://127.0.0.1:11434
seeds: [0]
run: services
budget: 2097152
needs: [ollama, 7b-model, gpu]
