# The Mixing Board with the frontier weights policy as its commander (no LLM): the programmed
# policy that labelled the weights data of the general fine-tuning preset
# (services/commander/mixing/policy.py), so a fine-tuned model can be compared with its teacher.
# Otherwise configs/mixing_scripted.yaml.
name: mixing_frontier
mode: mixing
enemy_mode: static
num_envs: 128
num_steps: 128
total_steps: 20000000
commander:
  backend: scripted
  scripted_policy: frontier
mixing:
  ema: true
  rollback: false
