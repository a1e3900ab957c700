# The sweep behind configs/mixing_fast.yaml (issue 21): the Mixing Board + scripted weights,
# configs/mixing_scripted.yaml (Tables 3 and 7) with PPO settings varied as in
# configs/sweeps/hrl_fast.yaml, plus the shaping's own knobs. The Mixing Board counts its
# windows and its lambda schedule in updates, so a smaller rollout also shortens them in env
# steps; the *_lam variants keep lambda's decay at the same env steps. Same 4 worlds as the HRL
# sweep; docs/benchmarks.md has the stages, the figures and the choice.
config: configs/mixing_scripted.yaml
worlds:
  - worlds/thesis.yaml
  - worlds/suite/gen-k2-d4-t2.yaml
  - worlds/suite/gen-k3-d4-t0.yaml
  - worlds/suite/gen-k4-d3-t1.yaml
seeds: 1
max_steps: 4000000
eval_episodes: 200
variants:
  default: {}
  steps64: {num_steps: 64}
  steps64_lam: {num_steps: 64, mixing.lambda_decay_updates: 1000}
  mb8: {ppo.num_minibatches: 8}
  epochs8: {ppo.num_epochs: 8}
  s64_mb8: {num_steps: 64, ppo.num_minibatches: 8}
  s64_mb8_lam: {num_steps: 64, ppo.num_minibatches: 8, mixing.lambda_decay_updates: 1000}
  s64_ep8: {num_steps: 64, ppo.num_epochs: 8}
  # the HRL sweep's choice (configs/hrl_fast.yaml), with and without lambda's schedule kept
  e64_mb8: {num_envs: 64, ppo.num_minibatches: 8}
  e64_mb8_lam: {num_envs: 64, ppo.num_minibatches: 8, mixing.lambda_decay_updates: 1000}
  pbrs0.1: {mixing.pbrs_scale: 0.1}
  pbrs0.025: {mixing.pbrs_scale: 0.025}
