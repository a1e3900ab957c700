# HRL (the Meta-Controller, chapter 6) with the DAG oracle: the programmed commander and the
# reference the four LLM columns of Tables 8 and 9 are compared with. Fixed budget, no early
# stop, so every seed has the same number of updates for Table 9. The target-KL guard is
# Listing 5's (ppo.kl_guard: minibatch, the default since 2026-12-18); hrl_oracle_epoch_mean is
# the epoch-mean guard the earlier figures used.
name: hrl_oracle
description: HRL Meta-Controller, DAG oracle commander
thesis: Tables 8, 9 (reference for the four HRL columns); Figures 22-26
base: configs/hrl_oracle.yaml
overrides:
  stop_at_goal_rate: null
  ppo:
    torch_threads: 1  # a shared 2-core machine: one thread stalls less when others hold the cores
seeds: [0, 1, 2]
run: in-process
budget: 3000000
needs: []
