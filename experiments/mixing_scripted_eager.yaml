# Not in the thesis: the EMA ablation pair with a more eager critic trigger (plateau epsilon
# 0.05 instead of 0.02, z threshold 0.5 instead of 1.5, cooldown 10 updates). With Table 3's
# trigger the scripted commander never intervened within 2.5M steps (153 updates), so
# mixing_scripted and mixing_noema were identical; here interventions happen, so EMA can matter.
# EMA per update (mixing.ema_mode: per_update, the default since 2026-12-18: eq. 21 every update
# toward the latest reply); mixing_scripted_eager_per_reply is the one-step-per-reply variant.
name: mixing_scripted_eager
description: Mixing Board, scripted weights commander, EMA on (per update), eager trigger (our addition)
thesis: Table 10 (With-EMA) mechanism, Figures 27-29; trigger settings differ from Table 3
base: configs/mixing_scripted.yaml
overrides:
  mixing:
    plateau_eps: 0.05
    z_sigma: 0.5
    cooldown: 10
  ppo:
    torch_threads: 1  # a shared 2-core machine: one thread stalls less when others hold the cores
seeds: [0, 1, 2]
run: in-process
budget: 2500000
needs: []
