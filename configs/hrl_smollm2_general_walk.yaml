# HRL (the Meta-Controller) with the walk adapter (finetune/adapters/smollm2-general-walk:
# trained 2026-12-24 on the walk form for assignments, the goal's needs back from the goal before
# the plan trace, and the verdicts form for weights) decoded under the walk scaffold. Another
# world: `--world FILE` (the held-out worlds are in
# finetune/adapters/smollm2-general/heldout-worlds/; the thesis world is held out too). Its
# baseline on the same world: configs/hrl_oracle.yaml.
name: hrl_smollm2_general_walk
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
  adapter: finetune/adapters/smollm2-general-walk
  scaffold: walk
  scaffold_needs: copy  # a need's count repeats the model's own count of that item (docs/finetune.md)
  weights_dag: true
  weights_check: true
  weights_check_status: true
  reasoning_tokens: 384  # the reflection's free text; the scaffolded checklist has no budget
  timeout_s: 120
  fallback: previous
