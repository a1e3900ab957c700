# The Mixing Board with the verdicts adapter (finetune/adapters/smollm2-general-verdicts) on a
# held-out world with traps (K 3, 5 layers, 2 traps: gen-heldout-s900002), decoded under the
# scaffolds (the checklist in its verdicts form: per target its lock flag, facts, then status
# and logit; the statuses line repeats the verdicts as literals).
# Its baselines on the same world: configs/mixing_frontier.yaml (the policy the adapter learnt
# the weights from) and configs/mixing_scripted.yaml, with `--world` that file.
name: mixing_smollm2_general_verdicts_trap
mode: mixing
world: finetune/adapters/smollm2-general/heldout-worlds/gen-heldout-s900002-k3-d5-b2-t2.yaml
enemy_mode: static
num_envs: 128
num_steps: 128
total_steps: 20000000
ppo:
  torch_threads: 1
commander:
  backend: hf
  model: smollm2
  adapter: finetune/adapters/smollm2-general-verdicts
  scaffold: plan
  scaffold_needs: copy
  weights_dag: true
  weights_check: true
  weights_check_status: true
  timeout_s: 120
mixing:
  ema: true
  rollback: false
