# The Mixing Board (thesis chapter 5) with the scripted weights commander (a fixed priority
# hierarchy derived from the DAG, no LLM): planner goals + PBRS, Table 3 values as defaults.
# The thesis ran the Mixing Board on the static-enemy world and with auto-rollback off.
name: mixing_scripted
mode: mixing
enemy_mode: static
num_envs: 128
num_steps: 128
total_steps: 20000000
commander:
  backend: scripted
mixing:
  ema: true
  rollback: false
