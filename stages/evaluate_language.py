"""Stage evaluate_language: the language planner in the real env, per skill, from the evaluation starts.

Each model (the planner; the plan-free baseline policy when train_language_policy made one) runs
evaluate.episodes episodes per skill (the same starts as evaluate) twice: with the skill's training
phrasings and with its held-out ones (episode i gets phrasing i mod n). The planner samples a plan of
language.horizon steps, executes language.execute actions, and re-plans. → data/metrics/language/eval.json
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from diwa import paths
from diwa.config import LanguageConfig, load_stage_params, params_hash, resolve_device
from diwa.envs import get_env_spec
from diwa.errors import DataError
from diwa.evaluation.rollout import evaluate_policy
from diwa.evaluation.stats import success_summary
from diwa.guards import read_checkpoint
from diwa.language.chains import BindFn, Chain, chain_summary, rollout_chains, sample_chains
from diwa.language.flat import InstructionProjection, instruction_act
from diwa.language.instruct import planner_text as instruction_text
from diwa.language.train import load_planner
from diwa.policy import load_policy
from diwa.tracking import stage_run
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import make_env, parse_args, progress, repo_root, run_main, skill_spec, write_json
from stages.train_planner import load_instructions

SPLITS = ("train", "heldout")


def _models(root: Path, cfg: LanguageConfig, device: torch.device
            ) -> dict[str, tuple[Callable[..., Any], int, int, list[str]]]:
    """Each trained language model: (act builder from instruction rows, execute, obs horizon, skills). The
    planner samples with cfg's guidance, DDIM steps and execute (sampling settings, not the checkpoint's)."""
    checkpoint = read_checkpoint(root / paths.PLANNER, made_by="train_planner")
    planner, skills = load_planner(checkpoint, device, made_by="train_planner")
    if cfg.horizon != planner.horizon or cfg.execute > planner.horizon:
        raise DataError(f"{paths.PLANNER} plans {planner.horizon} steps, params say language.horizon "
                        f"{cfg.horizon} (execute {cfg.execute}): re-run train_planner")
    projection = checkpoint.get("instruction_projection")  # decoded once, not per bound batch
    projection = None if projection is None else InstructionProjection.from_state(projection)

    def bind(tab: Any, pick: list[int]) -> Callable[[np.ndarray], np.ndarray]:
        tokens, mask = planner_text(projection, tab, pick)
        return planner.bind(tokens.to(device), mask.to(device), guidance=cfg.guidance, ddim_steps=cfg.ddim_steps)

    models = {"planner": (bind, cfg.execute, 1, skills)}
    for name, path, made_by in (("policy", paths.LANGUAGE_POLICY, "train_language_policy"),
                                ("finetuned", paths.LANGUAGE_FINETUNED, "finetune_language"),
                                ("gaussian", paths.LANGUAGE_GAUSSIAN, "train_language_gaussian")):
        if (root / path).exists():
            models[name] = _instruction_policy(root, path, device, made_by)
    return models


def planner_text(projection: InstructionProjection | None, tab: Any, pick: Sequence[int]
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """What the planner reads for instruction rows `pick` of table `tab` (diwa.language.instruct.planner_text)."""
    pick = list(pick)
    return instruction_text(projection, tab.tokens[pick], tab.mask[pick], tab.pooled[pick])


def load_instruction_policy(root: Path, rel: str, device: torch.device, made_by: str
                            ) -> tuple[Any, InstructionProjection, list[str]]:
    """A plan-free language policy's checkpoint at root / rel: the policy, its instruction projection, its skills."""
    checkpoint = read_checkpoint(root / rel, made_by=made_by)
    if "instruction_projection" not in checkpoint:
        raise DataError(f"{rel} has no instruction projection: re-run {made_by}")
    return (load_policy(checkpoint, device, made_by=made_by),
            InstructionProjection.from_state(checkpoint["instruction_projection"]), list(checkpoint["skills"]))


def _instruction_policy(root: Path, rel: str, device: torch.device, made_by: str
                        ) -> tuple[Callable[..., Any], int, int, list[str]]:
    """A plan-free language baseline's entry of `_models`, from its checkpoint at root / rel."""
    policy, project, skills = load_instruction_policy(root, rel, device, made_by)
    return (lambda tab, pick: instruction_act(policy, project(tab.pooled[pick])), policy.cfg.execute,
            policy.cfg.obs_horizon, skills)


def chain_picks(chains: Sequence[Chain], indices: Sequence[int], k: int, skills: Sequence[str],
                rows: Sequence[Sequence[int]]) -> list[int]:
    """The instruction row of subtask k of each chain in `indices`: phrasing (chain * length + k) mod n of its skill."""
    picks = []
    for c in indices:
        phrasings = rows[skills.index(chains[c].skills[k])]
        picks.append(phrasings[(c * len(chains[c].skills) + k) % len(phrasings)])
    return picks


def chain_bind(bind: Callable[..., Any], tab: Any, chains: Sequence[Chain], skills: Sequence[str]) -> BindFn:
    """rollout_chains' binder: the model bound to each live chain's subtask-k instruction from table `tab`."""
    return lambda alive, k: bind(tab, chain_picks(chains, alive, k, skills, tab.rows))


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["env", "demos", "language", "evaluate", "tracking"], args.overrides)
    cfg, ev, root = params.language, params.evaluate, repo_root()
    device = resolve_device(params.device, params.matmul_precision)
    models = _models(root, cfg, device)
    model, _ = load_world_model(str(root / paths.WORLD_MODEL), device, made_by="train_world_model")
    featurizer = Featurizer(model, device)
    env_cfg = params.env.model_copy(update={"obs_keys": list(model.obs_shapes)})
    seeds = [ev.start_seed + i for i in range(ev.episodes)]
    skills = models["planner"][3]
    table = {split: load_instructions(root, skills, split) for split in SPLITS}
    section = {"seed": params.seed, "device": params.device, "language": cfg.model_dump(), "evaluate": ev.model_dump(),
               "models": list(models)}
    metrics: dict = {"start_seeds": [seeds[0], seeds[-1]], "models": {name: {"skills": {}} for name in models}}
    with stage_run("evaluate_language", repo_root=root, cfg=params.tracking, params=section, seed=params.seed,
                   params_hash=params_hash(params, ["env", "language", "evaluate"])) as run, progress() as bar:
        task = bar.add_task("evaluate language", total=len(models) * len(skills) * len(SPLITS) * len(seeds))
        for skill in skills:
            envs = [make_env(skill_spec(params.env.name, skill), env_cfg, skill=skill)
                    for _ in range(min(ev.num_envs, ev.episodes))]
            for name, (bind, execute, obs_horizon, model_skills) in models.items():
                if skill not in model_skills:
                    raise DataError(f"the language {name} was trained on {model_skills}, not {skill}: re-run it")
                out = metrics["models"][name]["skills"].setdefault(skill, {})
                for split in SPLITS:
                    phrasings = table[split].rows[skills.index(skill)]
                    torch.manual_seed(params.seed)  # every split and model draws the same noise
                    successes, lengths = [], []
                    for lo in range(0, len(seeds), len(envs)):
                        batch = seeds[lo: lo + len(envs)]
                        pick = [phrasings[(lo + i) % len(phrasings)] for i in range(len(batch))]
                        result = evaluate_policy(envs, bind(table[split], pick), featurizer, skill=skill,
                                                 start_seeds=batch, max_steps=ev.max_steps, execute=execute,
                                                 obs_horizon=obs_horizon)
                        successes += result.successes
                        lengths += result.lengths
                        bar.advance(task, len(batch))
                    out[split] = success_summary(successes, lengths)
                    run.log_metrics({f"{name}/{skill}/{split}/success_rate": out[split]["success_rate"]})
            for env in envs:
                env.close()
        if cfg.chains:
            spec = get_env_spec(params.env.name)
            envs = [make_env(spec, env_cfg) for _ in range(min(ev.num_envs, cfg.chains))]
            chains = sample_chains(envs[0], cfg.chain_start_seed, cfg.chains, skills, cfg.chain_length)
            metrics["chain_seeds"] = [chains[0].seed, chains[-1].seed]  # scenes admitting no chain are skipped
            task = bar.add_task("language chains", total=len(models) * len(SPLITS) * len(chains))
            for name, (bind, execute, obs_horizon, _) in models.items():
                out = metrics["models"][name].setdefault("chains", {})
                for split in SPLITS:
                    torch.manual_seed(params.seed)
                    lengths = rollout_chains(envs, chain_bind(bind, table[split], chains, skills), featurizer, chains,
                                             max_steps=ev.max_steps, execute=execute, obs_horizon=obs_horizon)
                    bar.advance(task, len(chains))
                    out[split] = chain_summary(lengths, cfg.chain_length)
                    run.log_metrics({f"{name}/chains/{split}/average_length": out[split]["average_length"]})
            for env in envs:
                env.close()
        for name, block in metrics["models"].items():
            for split in SPLITS:
                block[f"mean_{split}"] = float(np.mean([block["skills"][s][split]["success_rate"] for s in skills]))
                run.log_metrics({f"{name}/mean_{split}": block[f"mean_{split}"]})
        write_json(root / paths.metrics("language/eval"), metrics)


if __name__ == "__main__":
    run_main(main)
