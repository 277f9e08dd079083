"""Latent success classifier: P(success | world-model feature), the reward in imagination."""
from diwa.reward.classifier import (SuccessClassifier, build_classifier, classifier_loss, classifier_reward,
                                    supervised_nt_xent)
from diwa.reward.train import (BalancedSampler, LabelledFeatures, auroc, build_dataset, classification_metrics,
                               classifier_checkpoint, load_classifier, predict_probabilities, train_classifier)

__all__ = ["BalancedSampler", "LabelledFeatures", "SuccessClassifier", "auroc", "build_classifier", "build_dataset",
           "classification_metrics", "classifier_checkpoint", "classifier_loss", "classifier_reward", "load_classifier",
           "predict_probabilities", "supervised_nt_xent", "train_classifier"]
