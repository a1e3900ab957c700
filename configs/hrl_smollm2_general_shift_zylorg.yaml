# configs/hrl_smollm2_general.yaml with the semantic shift of thesis 7.4.3 on the Meta-Controller:
# from update 20 on, the commander's prompts call the Workbench "Zylorg" (nothing in the world
# changes). The adapter never saw the thesis world; does it keep deciding right?
name: hrl_smollm2_general_shift_zylorg
mode: hrl
num_envs: 128
num_steps: 128
total_steps: 10000000
hrl:
  reflection: true
ppo:
  torch_threads: 1
commander:
  backend: hf
  model: smollm2
  adapter: finetune/adapters/smollm2-general
  reasoning_tokens: 320
  timeout_s: 120
  fallback: previous
shift:
  at_update: 20
  aliases: {workbench: Zylorg}
