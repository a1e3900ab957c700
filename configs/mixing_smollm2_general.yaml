# The Mixing Board with the commander fine-tuned across worlds (SmolLM2-135M-Instruct + the
# smollm2-general LoRA adapter) answering the weight queries; Table 3's trigger, EMA per update,
# rollback off, as configs/mixing_scripted.yaml. Its teacher is configs/mixing_frontier.yaml.
name: mixing_smollm2_general
mode: mixing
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
