# Semantic shift (thesis 7.4.3): at update 500 (8.2M steps at 128x128 per update) the Workbench
# is renamed "Furnace" in the commander's prompt space only; nothing in the world changes.
# scripted weights commander (it ignores names, so a control run).
name: mixing_shift_furnace
description: Mixing Board, Workbench -> Furnace at update 500, scripted weights commander (it ignores names, so a control run)
thesis: Figures 30, 31 (Furnace run)
base: configs/mixing_shift_furnace.yaml
overrides:
  commander:
    backend: scripted
  ppo:
    torch_threads: 1  # a shared 2-core machine: one thread stalls less when others hold the cores
seeds: [0]
run: in-process
budget: 9000000
needs: []
