# Not in the thesis: the EMA ablation pair with a more eager critic trigger (plateau epsilon
# 0.05 instead of 0.02, z threshold 0.5 instead of 1.5, cooldown 10 updates). With Table 3's
# trigger the scripted commander never intervened within 2.5M steps (153 updates), so
# mixing_scripted and mixing_noema were identical; here interventions happen, so EMA can matter.
# EMA once per reply (mixing.ema_mode: per_reply: each reply moves the weights 20% of the way,
# then they stay; the code's behaviour before 2026-12-18). mixing_scripted_eager blends per update.
name: mixing_scripted_eager_per_reply
description: Mixing Board, scripted weights commander, EMA on (per reply), eager trigger (our addition)
thesis: Table 10 (With-EMA) mechanism, Figures 27-29; trigger settings differ from Table 3
base: configs/mixing_scripted.yaml
overrides:
  mixing:
    plateau_eps: 0.05
    z_sigma: 0.5
    cooldown: 10
    ema_mode: per_reply
  ppo:
    torch_threads: 1  # a shared 2-core machine: one thread stalls less when others hold the cores
seeds: [0, 1, 2]
run: in-process
budget: 2500000
needs: []
