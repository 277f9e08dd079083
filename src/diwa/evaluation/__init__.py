"""Evaluation of policies in the real simulator: rollouts through the world-model filter, success statistics."""
from diwa.evaluation.rollout import EvalResult, evaluate_from_starts, evaluate_policy
from diwa.evaluation.stats import difference_interval, imagination_calibration, success_summary, wilson_interval

__all__ = ["EvalResult", "difference_interval", "evaluate_from_starts", "imagination_calibration", "evaluate_policy", "success_summary", "wilson_interval"]
