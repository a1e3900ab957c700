# The EMA ablation (thesis 7.4.1): the same Mixing Board with the EMA layer bypassed, so each
# intervention's softmax weights apply at once. The "No-EMA" column of Table 10.
name: mixing_noema
description: Mixing Board, scripted weights commander, EMA off (ablation)
thesis: Table 10 (No-EMA); Figures 27-29
base: configs/mixing_noema.yaml
overrides:
  ppo:
    torch_threads: 1  # a shared 2-core machine: one thread stalls less when others hold the cores
seeds: [0]
run: in-process
budget: 2500000
needs: []
