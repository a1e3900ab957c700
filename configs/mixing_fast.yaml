# The Mixing Board + scripted weights, tuned for sample efficiency (issue 21):
# configs/mixing_scripted.yaml (Tables 3 and 7) with the setting the HRL sweep chose
# (configs/hrl_fast.yaml: 64 envs, 8 minibatches of 1,024), which also won the Mixing Board's
# own sweep (configs/sweeps/mixing_fast.yaml, 4 worlds). Keeping lambda's decay at the same env
# steps (lambda_decay_updates 1000) did not help, so Table 3's 500 updates stay. Figures in
# docs/benchmarks.md, "Sample-efficient presets". For thesis reproductions use
# configs/mixing_scripted.yaml.
# ppo.fused (since 2026-12-24): the fused update (docs/benchmarks.md, "The fused update").
name: mixing_fast
mode: mixing
enemy_mode: static
num_envs: 64
num_steps: 128
total_steps: 20000000
commander:
  backend: scripted
ppo:
  num_minibatches: 8
  fused: true
mixing:
  ema: true
  rollback: false
