"""The Mixing Board's commander side (thesis chapter 5): from training statistics to weights.

Once per PPO update the learner hands the board its statistics (per-subtask completion rates,
per-agent TD-error mean and variance, mean environment reward). The board

1. applies a commander reply that became *pending* since the last update (5.7): the reply's
   JSON logits are parsed (5.4), clipped (5.5), turned into a budget-preserving weight vector by
   a temperature softmax (eq. 20), masked by the DAG guardrails (5.2), and blended into the
   active weights by an EMA (eq. 21);
2. checks the auto-rollback (eq. 22; off by default, as in the thesis's experiments);
3. runs the two-stage critic trigger (5.3: plateau gate, then TD-variance z-score, eqs. 18-19)
   and, when it fires, builds the situation report (5.4) and submits it to the backend through
   the asynchronous :class:`WeightBridge` (5.7): training goes on with the previous weights;
4. advances the shaping decay lambda_t (eq. 25).

The weight vector is indexed by ``spec.targets`` (one weight per target: in the default world
wood, stone, workbench, iron, bridge, enemy, gold) and always sums to the budget K.
Defaults are Table 3's values (:class:`MixingConfig`). Plain Python + NumPy: the commander
service (and an in-process trainer) call it; nothing here touches the bus or torch.

Choices where the thesis is silent (see the docstrings for details):

- **Sum clip** (W_bound = 15): after each logit is clipped to [-3, 3], if the sum exceeds 15
  the positive logits are scaled down together so the sum equals 15 (ranking and signs kept).
- **Guardrail**: a target is allowed when at least one of its subtasks has every (transitive)
  prerequisite subtask reached, i.e. completion >= ``guardrail_threshold`` (the completion-rate
  analogue of ``WorldSpec.feasible_targets``); disallowed weights are zeroed and the rest is
  rescaled to the budget.
- **rho** (the plateau gate's success rate) is the mean completion rate over all subtasks of
  the world, unless the caller supplies a success rate.

The package, one concern a module: ``budget`` (clip, softmax budget, EMA, guardrails, lambda
schedule), ``trigger`` (critic trigger, rollback), ``report`` (situation report, weights reply),
``board`` (the board and its asynchronous bridge to the commander backend).
"""

from dagcraft.config import MixingConfig
from dagcraft.services.commander.mixing.board import MixingBoard, Reply, WeightBridge
from dagcraft.services.commander.mixing.budget import (
    LambdaSchedule,
    apply_guardrails,
    clip_logits,
    ema,
    guardrail_mask,
    softmax_budget,
)
from dagcraft.services.commander.mixing.report import (
    INSTRUCTION,
    Intervention,
    ParsedWeights,
    parse_weights_reply,
    situation_report,
    target_depths,
    weight_key,
    weight_keys,
)
from dagcraft.services.commander.mixing.trigger import CriticTrigger, Rollback, TriggerResult

__all__ = [
    "INSTRUCTION",
    "CriticTrigger",
    "Intervention",
    "LambdaSchedule",
    "MixingBoard",
    "MixingConfig",
    "ParsedWeights",
    "Reply",
    "Rollback",
    "TriggerResult",
    "WeightBridge",
    "apply_guardrails",
    "clip_logits",
    "ema",
    "guardrail_mask",
    "parse_weights_reply",
    "situation_report",
    "softmax_budget",
    "target_depths",
    "weight_key",
    "weight_keys",
]
