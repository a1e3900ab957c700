# HRL (the Meta-Controller) with the plan adapter (finetune/adapters/smollm2-general-plan:
# trained on the named checklist + the allocation trace, 2026-12-22) decoded under the plan
# scaffold, the way it scored 16/27 held-out assignment replies (its README). Not run in the
# loop yet. Another world: `--world FILE` (its held-out worlds are in
# finetune/adapters/smollm2-general/heldout-worlds/, the thesis world is held out too).
name: hrl_smollm2_general_plan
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
  adapter: finetune/adapters/smollm2-general-plan
  scaffold: plan
  weights_dag: true
  reasoning_tokens: 384  # the reflection's free text; the scaffolded checklist has no budget
  timeout_s: 120
  fallback: previous
