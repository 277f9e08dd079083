"""Evaluation of policies in the real simulator: rollouts through the world-model filter, success statistics."""
from diwa.evaluation.rollout import EvalResult, evaluate_policy
from diwa.evaluation.stats import difference_interval, success_summary, wilson_interval

__all__ = ["EvalResult", "difference_interval", "evaluate_policy", "success_summary", "wilson_interval"]
