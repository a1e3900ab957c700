# Sparse baseline (thesis 7.1, Figures 19 and 21): plain MAPPO on the environment reward,
# every option slot IDLE. The thesis's baseline stalls at Iron; a bounded budget shows the stall.
name: sparse
description: Sparse MAPPO baseline (no commander, no shaping)
thesis: Figures 19, 21 (baseline curve); 7.2 text (Pickaxe at 1.1M, Iron 0%)
base: configs/sparse.yaml
seeds: [0]
run: in-process
budget: 5000000
needs: []
