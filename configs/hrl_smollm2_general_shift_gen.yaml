# configs/hrl_smollm2_general_check.yaml on a generated held-out world with a semantic shift:
# from update 20 on, the commander's prompts call its Grotto "Vexhollow" (a word of no
# vocabulary). `dagcraft bench train` reports llm_renamed_oracle_agreement.
name: hrl_smollm2_general_shift_gen
mode: hrl
world: finetune/adapters/smollm2-general/heldout-worlds/gen-heldout-s900001-k2-d4-b3-t0.yaml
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
  aliases: {grotto: Vexhollow}
