# Overhead (thesis 7.4.2): the same fixed budget of 128 updates (128 x 128 x 128 = 2,097,152 env
# steps) with every service a process over Zenoh; compare the recorded wall time (TrainingStats.wall_s
# and the recording's time range). Commander: the programmed commander (DAG oracle).
name: overhead_oracle
description: Overhead, HRL 128 updates as services, the programmed commander (DAG oracle)
thesis: 7.4.2 (8.30 h programmed, 12.27 h cloud API, 7.78 h local Qwen)
base: configs/hrl_oracle.yaml
overrides:
  stop_at_goal_rate: null
  commander:
    backend: oracle
seeds: [0]
run: services
budget: 2097152
needs: []
