# The Mixing Board with an OpenAI-compatible chat endpoint (the thesis's cloud commander was
# Gemini 2.5 Flash Lite; any OpenAI-compatible server: vLLM, llama.cpp server, a cloud API).
name: mixing_openai
description: Mixing Board, commander behind an OpenAI-compatible endpoint
thesis: Figures 19-21 (Gemini curve, 198 interventions)
base: configs/mixing_scripted.yaml
overrides:
  commander:
    backend: openai
    weights_dag: false  # the thesis's prompt: the situation report alone (5.4)
    model: gemini-2.5-flash-lite
    base_url: http://127.0.0.1:8000/v1
    api_key_env: OPENAI_API_KEY
seeds: [0]
run: in-process
budget: 20000000
needs: [openai-endpoint]
