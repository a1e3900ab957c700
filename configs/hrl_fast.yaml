# HRL + oracle, tuned for sample efficiency (issue 21): configs/hrl_oracle.yaml (Table 7) with
# half the envs per rollout (64 x 128 = 8,192 env steps an update) and 8 minibatches of 1,024,
# i.e. 4x the optimizer steps per env step at the same learning rate, epochs and compute per
# sample. Chosen by the sweep configs/sweeps/hrl_fast.yaml on 4 worlds (the thesis world and 3
# generated ones, K = 2-4) and checked on the suite's other 7; figures, the stages and what
# did not pay (more epochs alone, 32 envs, a higher lr) in docs/benchmarks.md. For thesis
# reproductions use configs/hrl_oracle.yaml.
# ppo.fused (since 2026-12-24): the fused update, the same update to float rounding, ~1.1x
# faster here (minibatches of 1,024 rows; ~1.4x at Table 7's 4,096): docs/benchmarks.md.
name: hrl_fast
mode: hrl
num_envs: 64
num_steps: 128
total_steps: 10000000
commander:
  backend: oracle
ppo:
  num_minibatches: 8
  fused: true
