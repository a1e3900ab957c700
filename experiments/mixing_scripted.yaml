# The Mixing Board with the scripted weights commander (a fixed DAG priority hierarchy, no LLM):
# what an LLM Mixing Board is compared against; the "With-EMA" column of Table 10.
name: mixing_scripted
description: Mixing Board, scripted weights commander, EMA on (alpha 0.2), static enemy
thesis: Table 10 (With-EMA); Figures 19-21 (the LLM Mixing Boards), 27-29
base: configs/mixing_scripted.yaml
overrides:
  ppo:
    torch_threads: 1  # a shared 2-core machine: one thread stalls less when others hold the cores
seeds: [0]
run: in-process
budget: 2500000
needs: []
