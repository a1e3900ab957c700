# The sweep behind configs/hrl_fast.yaml (issue 21): HRL + oracle, PPO settings varied one at a
# time from configs/hrl_oracle.yaml (Table 7), then combined. `dagcraft bench sweep
# configs/sweeps/hrl_fast.yaml [--only a,b] [--worlds ...] --out F`; docs/benchmarks.md has the
# stages, the figures and the choice. The worlds are 4 of the 11 of worlds/suite (K = 2, 3, 4,
# with and without traps, the thesis world among them so it is not the only one); the other 7
# check the chosen preset afterwards, worlds the sweep never saw.
config: configs/hrl_oracle.yaml
worlds:
  - worlds/thesis.yaml
  - worlds/suite/gen-k2-d4-t2.yaml
  - worlds/suite/gen-k3-d4-t0.yaml
  - worlds/suite/gen-k4-d3-t1.yaml
seeds: 1
max_steps: 3000000
eval_episodes: 200
variants:
  default: {}
  # rollout size: more updates per env step at the same epochs
  steps64: {num_steps: 64}
  steps32: {num_steps: 32}
  envs64: {num_envs: 64}
  # optimiser
  lr1e-3: {ppo.lr: 1.0e-3}
  lr2e-3: {ppo.lr: 2.0e-3}
  epochs8: {ppo.num_epochs: 8}
  mb8: {ppo.num_minibatches: 8}
  kl_off: {ppo.target_kl: null}
  kl0.03: {ppo.target_kl: 0.03}
  # exploration and capacity
  ent0.003: {ppo.ent_coef: 0.003}
  wide: {ppo.actor_hidden: 128, ppo.critic_hidden: 256}
  # stage 2: the one-at-a-time winners combined (all raise the optimizer steps per env step)
  s64_mb8: {num_steps: 64, ppo.num_minibatches: 8}
  s64_ep8: {num_steps: 64, ppo.num_epochs: 8}
  e64_mb8: {num_envs: 64, ppo.num_minibatches: 8}
  mb8_ep8: {ppo.num_minibatches: 8, ppo.num_epochs: 8}
  s64_mb8_lr1e-3: {num_steps: 64, ppo.num_minibatches: 8, ppo.lr: 1.0e-3}
  # stage 3: does the best combination's trend go on (smaller rollout, more minibatches)?
  e64_mb16: {num_envs: 64, ppo.num_minibatches: 16}
  e32_mb8: {num_envs: 32, ppo.num_minibatches: 8}
  e64_mb8_lr1e-3: {num_envs: 64, ppo.num_minibatches: 8, ppo.lr: 1.0e-3}
