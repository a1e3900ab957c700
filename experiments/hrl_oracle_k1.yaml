# HRL (the Meta-Controller, chapter 6) with the DAG oracle, the target-KL guard as Listing 5
# writes it in full: per minibatch (the default) on the k1 estimate, (-logratio).mean()
# (ppo.kl_estimator: k1; the default is CleanRL's k3). Fixed budget, no early stop, so every
# seed has the same number of updates for Table 9's early-stop row (docs/decisions.md, MAPPO).
name: hrl_oracle_k1
description: HRL Meta-Controller, DAG oracle commander, target-KL guard on Listing 5's k1 estimate
thesis: Table 9 (early-stop row); Listing 5
base: configs/hrl_oracle.yaml
overrides:
  stop_at_goal_rate: null
  ppo:
    kl_estimator: k1
    torch_threads: 1  # a shared 2-core machine: one thread stalls less when others hold the cores
seeds: [0, 1, 2]
run: in-process
budget: 3000000
needs: []
