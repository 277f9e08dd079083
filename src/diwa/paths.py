"""Every artifact of the DAG by name, relative to the repository root (dvc.yaml's outs are these paths).

Stages and bench/ join them to the repo root; the library never opens a file by a name of its own.
"""
from __future__ import annotations

ENV_INFO = "data/env.json"  # what params env.name is made of: its module's source hashes, package versions (env_info)
PLAY = "data/play.hdf5"  # task-agnostic play (collect_play)
PLAY_LATENTS = "data/latents/play.hdf5"  # play encoded by the world model (encode_play)
WORLD_MODEL = "data/world_model.pt"  # the frozen RSSM every downstream stage reads
WORLD_MODEL_RESUME = "data/checkpoints/world_model.pt"  # train_world_model's resume checkpoint (not a DVC out)
DYNAMICS = "data/dynamics.pt"  # the state dynamics MLP that imagination steps with (imagination.dynamics: state)
INSTRUCTIONS = "data/language/instructions.npz"  # every skill's phrasings through the frozen text encoder
PLANNER = "data/language/planner.pt"  # the language-conditioned latent planner (train_planner)
LANGUAGE_POLICY = "data/language/policy.pt"  # the plan-free language baseline (train_language_policy)
LANGUAGE_FINETUNED = "data/language/finetuned.pt"  # the plan-free policy fine-tuned in imagination (finetune_language)
LANGUAGE_GAUSSIAN = "data/language/gaussian.pt"  # the same with a Gaussian (MSE) head, MCIL-like (train_language_gaussian)
REPORT_MD = "data/report/summary.md"
REPORT_JSON = "data/report/summary.json"
LANGUAGE_REPORT_MD = "data/report/language.md"  # the language pipeline's tables (report_language)


def demos(skill: str) -> str:
    """A skill's expert demonstrations (collect_demos)."""
    return f"data/demos/{skill}.hdf5"


def latents(skill: str) -> str:
    """A skill's demonstrations encoded by the world model (encode_demos)."""
    return f"data/latents/{skill}.hdf5"


def classifier(skill: str) -> str:
    """A skill's latent success classifier, the reward (train_classifier)."""
    return f"data/reward/{skill}.pt"


def run_key(skill: str, seed: int) -> str:
    """One policy run: `<skill>/seed<N>`, the folder in data/policy and the stem of its metrics and plots."""
    return f"{skill}/seed{seed}"


def policy(skill: str, seed: int, name: str) -> str:
    """A policy checkpoint of one run: name base (pretrain_policy), finetuned (finetune) or online (finetune_online)."""
    return f"data/policy/{run_key(skill, seed)}/{name}.pt"


def metrics(stage: str, key: str | None = None) -> str:
    """A stage's metrics JSON: data/metrics/<stage>.json, or data/metrics/<stage>/<key>.json per skill or run."""
    return f"data/metrics/{stage}.json" if key is None else f"data/metrics/{stage}/{key}.json"


def online_metrics(skill: str, seed: int) -> str:
    """The online DPPO baseline's metrics: beside the offline ones, inside report's data/metrics/finetune dependency."""
    return f"data/metrics/finetune/{skill}/online-seed{seed}.json"


def plot(name: str) -> str:
    """A plot: data/plots/<name>.png (name may hold a folder, e.g. finetune/<skill>/seed0)."""
    return f"data/plots/{name}.png"
