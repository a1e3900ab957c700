# configs/hrl_smollm2_general_check.yaml (the checklist adapter, plan scaffold, copied needs)
# with the semantic shift of thesis 7.4.3 on the Meta-Controller: from update 20 on, the
# commander's prompts call the Workbench "Furnace" (nothing in the world changes). The adapter
# never saw the thesis world; does it keep deciding right? `dagcraft bench train` reports
# llm_renamed_oracle_agreement: the share of its own decisions under the new name equal to the
# oracle's.
name: hrl_smollm2_general_shift_furnace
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
  adapter: finetune/adapters/smollm2-general-check
  scaffold: plan
  scaffold_needs: copy  # a need's count repeats the model's own count of that item (docs/finetune.md)
  weights_dag: true
  weights_check: true
  reasoning_tokens: 384  # the reflection's free text; the scaffolded checklist has no budget
  timeout_s: 120
  fallback: previous
shift:
  at_update: 20
  aliases: {workbench: Furnace}
