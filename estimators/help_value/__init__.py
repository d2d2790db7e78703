"""`help_value`: a learned score of what asking is worth now, from hindsight labels (issue 25).

On the agent's own episodes (its `help_data` seeds), every step is replayed with the expert in
control (`core.hindsight`) and labelled: help turns the agent's failure into a success
(`rescue`), or its success into a failure (`harm`). The risk network (`estimators.risk`),
with these two targets and fitted the same way (weighted BCE, AdamW; no epinet by default),
predicts both from the agent's GRU features, logits and intended action. The score is
`P(rescue) - harm_weight * P(harm)`: the expected change in success from asking now, where the
risk scores predict where the agent errs, whether or not help would change the outcome.
"""

from estimators.help_value.config import HELP_TARGETS, HelpStageConfig, HelpValueConfig
from estimators.help_value.estimator import HelpValueEstimator

__all__ = ["HELP_TARGETS", "HelpStageConfig", "HelpValueConfig", "HelpValueEstimator"]
