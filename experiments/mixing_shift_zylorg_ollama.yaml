# Semantic shift (thesis 7.4.3): at update 500 (8.2M steps at 128x128 per update) the Workbench
# is renamed "Zylorg" in the commander's prompt space only; nothing in the world changes.
# qwen2.5:7b commander via Ollama.
name: mixing_shift_zylorg_ollama
description: Mixing Board, Workbench -> Zylorg at update 500, qwen2.5:7b commander via Ollama
thesis: Figures 30, 31 (Zylorg run)
base: configs/mixing_shift_zylorg.yaml
overrides:
  shift:
    query: true  # ask the LLM once at the rename (a converged run keeps the trigger shut)
  commander:
    backend: ollama
    weights_dag: false  # the thesis's prompt: the situation report alone (5.4)
    model: qwen2.5:7b
    host: http://127.0.0.1:11434
seeds: [0]
run: in-process
budget: 10000000
needs: [ollama, 7b-model, gpu]
