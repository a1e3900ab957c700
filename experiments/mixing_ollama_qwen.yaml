# The Mixing Board with a local Qwen 2.5 7B commander served by Ollama ("LLM Dynamic (Local
# Qwen 2.5 7B)", thesis 7.1 and 7.2). Needs an Ollama server with qwen2.5:7b pulled.
name: mixing_ollama_qwen
description: Mixing Board, commander qwen2.5:7b via Ollama
thesis: Figures 19-21 (Qwen curve, 20 interventions)
base: configs/mixing_scripted.yaml
overrides:
  commander:
    backend: ollama
    weights_dag: false  # the thesis's prompt: the situation report alone (5.4)
    model: qwen2.5:7b
    host: http://127.0.0.1:11434
seeds: [0]
run: in-process
budget: 20000000
needs: [ollama, 7b-model, gpu]
