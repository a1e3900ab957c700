# HRL (the Meta-Controller) with an LLM commander served by Ollama: the compose deployment's
# `--profile llm` (docker-compose.yml: the `ollama` service at http://ollama:11434, the model
# pulled by `ollama-pull`). Everything else is configs/hrl_oracle.yaml (Table 7 defaults).
# While the model is absent or the server starts, every query fails fast and the fallback
# answers (commander.fallback: the previous option while feasible, else the oracle's): the run
# trains on, and the query logs say "fallback" with the server's error.
# Outside compose: `--set commander.host=http://127.0.0.1:11434` or edit host below.
name: hrl_ollama
mode: hrl
num_envs: 128
num_steps: 128
total_steps: 10000000
commander:
  backend: ollama
  model: qwen2.5:7b
  host: http://ollama:11434
  timeout_s: 30.0
