# HRL (the Meta-Controller, chapter 6) with the DAG oracle: the programmed commander and the
# reference the four LLM columns of Tables 8 and 9 are compared with. Fixed budget, no early
# stop, so every seed has the same number of updates for Table 9. This one tests the target-KL
# guard on the mean k3 estimate of each epoch (ppo.kl_guard: epoch_mean, the guard of the
# figures before 2026-12-18); hrl_oracle has Listing 5's per-minibatch guard (the default).
name: hrl_oracle_epoch_mean
description: HRL Meta-Controller, DAG oracle commander, target-KL guard on the epoch mean
thesis: Tables 8, 9 (reference for the four HRL columns); Figures 22-26
base: configs/hrl_oracle.yaml
overrides:
  stop_at_goal_rate: null
  ppo:
    kl_guard: epoch_mean
    torch_threads: 1  # a shared 2-core machine: one thread stalls less when others hold the cores
seeds: [0, 1, 2]
run: in-process
budget: 3000000
needs: []
