# Sparse baseline (thesis 7.1): plain MAPPO on the environment reward; no commander, no shaping.
# Every agent's option slot stays IDLE, so the network is the same as in the HRL runs.
name: sparse
mode: sparse
num_envs: 128
num_steps: 128
total_steps: 10000000
commander:
  backend: none
