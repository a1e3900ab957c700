# The EMA ablation (thesis 7.4.1): the Mixing Board with the exponential moving average off,
# so each intervention's softmax weights apply at once.
name: mixing_noema
mode: mixing
enemy_mode: static
num_envs: 128
num_steps: 128
total_steps: 20000000
commander:
  backend: scripted
mixing:
  ema: false
  rollback: false
