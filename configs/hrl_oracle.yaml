# HRL (the Meta-Controller, thesis chapter 6) with the oracle commander on the default world:
# the "programmed baseline" of 7.4.2. Table 7 values are the defaults (dagcraft/config.py).
name: hrl_oracle
mode: hrl
num_envs: 128
num_steps: 128
total_steps: 10000000
commander:
  backend: oracle
