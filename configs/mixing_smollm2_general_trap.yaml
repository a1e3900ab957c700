# configs/mixing_smollm2_general.yaml on a held-out world with traps (K 3, 5 layers, 2 traps:
# the general adapter's held-out world gen-heldout-s900002), where Table 3's trigger fires; its
# baselines on the same world are configs/mixing_frontier.yaml (the policy the adapter learnt
# the weights from) and configs/mixing_scripted.yaml (the fixed hierarchy), run with
# `dagcraft bench suite --worlds DIR` on a folder holding that world file.
name: mixing_smollm2_general_trap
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
  adapter: finetune/adapters/smollm2-general
  weights_dag: false  # the kept adapter was trained on the report alone (its README)
  reasoning_tokens: 128
  timeout_s: 120
mixing:
  ema: true
  rollback: false
