# configs/hrl_oracle.yaml on a generated suite world with 4 agents and a trap
# (worlds/suite/gen-k4-d3-t1.yaml: 6 items, depth 3): the soak of another world than the
# thesis's (issue 23; `dagcraft bench soak --config configs/soak/hrl_oracle_k4_trap.yaml`).
name: soak_k4_trap
mode: hrl
world: worlds/suite/gen-k4-d3-t1.yaml
num_envs: 128
num_steps: 128
total_steps: 10000000  # the soak sets its own budget (--total-steps)
commander:
  backend: oracle
