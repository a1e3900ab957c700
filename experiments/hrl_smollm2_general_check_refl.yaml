# HRL Meta-Controller with an LLM commander that never saw this world: SmolLM2-135M-Instruct + the
# general checklist adapter (finetune/adapters/smollm2-general-check: trained on 50 generated and
# suite worlds, the thesis world held out), decoded under the plan scaffold with copied needs,
# reflection on. Beside hrl_smollm2_adapter_refl (an adapter trained on this world's states) it
# asks whether the adapter's decisions on the thesis world come from the DAG, not from memory.
name: hrl_smollm2_general_check_refl
description: HRL, SmolLM2-135M-Instruct + the general checklist adapter (thesis world held out in its training), reflection on
thesis: Tables 8, 9 (a SmolLM2 counterpart of the QLoRA columns, on a world the adapter never saw); Figures 22-26
base: configs/hrl_smollm2_general_check.yaml
overrides:
  stop_at_goal_rate: null
seeds: [0, 1, 2]
run: in-process
budget: 3000000
needs: [llm-backend, adapter]
