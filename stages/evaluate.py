"""Stage evaluate: one skill's base and fine-tuned policies in the real simulator → data/metrics/eval/<skill>/seed<N>.json.

Every policy starts from the same seeded start states (episode i resets with seed
evaluate.start_seed + i, the skill's precondition met), sees the world model's filtered features
of the real observations, samples a chunk, executes `policy.execute` actions and replans. Success
is the oracle's; rates come with 95% Wilson intervals.

With evaluate.imagined_repeats > 0 each policy is also run in fine-tuning's imagination (the
`imagination` params: dynamics, reward and success rule) from the first frame of every real episode:
the imagined success rate beside the real one, and whether imagination succeeds on the starts that
succeed for real, say how far the fine-tuning signal can be trusted. The deeper probes of imagination
(replayed actions, the reward on real frames, action noise, branching) are bench/probes/imagination_fidelity.py.

On PlayTable each policy's entry also has `modes`: which of the expert's two strategies its successful
episodes followed (diwa.evaluation.modes, from the observations the rollouts already keep), beside the
strategies recorded in the demos and the recogniser's accuracy on those demos.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from diwa import paths
from diwa.compare import register_policy
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.data.hdf5 import EpisodeReader
from diwa.errors import ConfigError
from diwa.evaluation import EvalResult, evaluate_from_starts, imagination_calibration
from diwa.evaluation.modes import RULES, mode_coverage, recogniser_accuracy, rollout_modes
from diwa.evaluation.rollout import rollout_strip
from diwa.evaluation.video import caption, ffmpeg_executable, upscale, write_video
from diwa.guards import CheckpointError, rerun_hint
from diwa.imagination import Imagination
from diwa.policy import load_policy
from diwa.tracking import git_commit, stage_run
from diwa.world_model.dynamics import stack_state
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import (make_env, parse_args, progress, repo_root, run_main, seeded_params, skill_argument,
                           skill_imagination, skill_spec, write_json)

POLICIES = ("base", "finetuned")
MADE_BY = {"base": "pretrain_policy", "finetuned": "finetune"}  # the stage that writes each policy


def _rollout_video(frames: np.ndarray, stem: Path, *, outcome: bool) -> Path:
    """One rendered episode (T, H, W, 3) as a short captioned video at `stem` + .mp4 where an ffmpeg exists
    (imageio-ffmpeg's, a dependency), else .gif; at the env's 25 frames per second, upscaled 2x."""
    clip = caption(upscale(frames, 2), f"{stem.name}: {'success' if outcome else 'failure'}")
    return write_video(clip, stem.with_suffix(".mp4" if ffmpeg_executable() else ".gif"), fps=25.0)


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv, skill_argument("skill to evaluate", seeded=True))
    params = seeded_params(load_stage_params(args.params, ["env", "imagination", "evaluate", "tracking"],
                                             args.overrides), args.seed)
    cfg, root, skill = params.evaluate, repo_root(), args.skill
    key = paths.run_key(skill, params.seed)
    if cfg.render_episodes > 0:  # before MuJoCo is imported (it reads MUJOCO_GL once)
        from diwa.envs.rendering import select_backend

        select_backend(params.env.render_backend)
    spec = skill_spec(params.env.name, skill)
    if cfg.render_episodes > 0 and not spec.cameras:
        raise ConfigError(f"evaluate.render_episodes: env {spec.name!r} declares no cameras to render (set it to 0)")
    camera = spec.cameras[0] if spec.cameras else ()  # the env's first declared camera renders the strips
    device = resolve_device(params.device, params.matmul_precision)
    model, _ = load_world_model(str(root / paths.WORLD_MODEL), device, made_by="train_world_model")
    featurizer = Featurizer(model, device)
    obs_keys = list(model.obs_shapes)
    env_cfg = params.env.model_copy(update={"obs_keys": obs_keys})
    envs = [make_env(spec, env_cfg, skill=skill) for _ in range(min(cfg.num_envs, cfg.episodes))]
    seeds = [cfg.start_seed + i for i in range(cfg.episodes)]
    present = [name for name in POLICIES if (root / paths.policy(skill, params.seed, name)).exists()]
    if "base" not in present:
        raise CheckpointError(f"{paths.policy(skill, params.seed, 'base')}: no such file"
                              f"{rerun_hint(MADE_BY['base'], missing=True)}")
    section = {"seed": params.seed, "device": params.device, "evaluate": cfg.model_dump(), "policies": present}
    metrics: dict = {"start_seeds": [seeds[0], seeds[-1]], "imagination_dynamics": params.imagination.dynamics}
    demo_modes = demo_mode_labels(root / paths.demos(skill), spec.name, skill, obs_keys)
    with stage_run("evaluate", repo_root=root, cfg=params.tracking, params=section, skill=skill,
                   seed=params.seed, params_hash=params_hash(params, ["env", "evaluate"])) as run, progress() as bar:
        imagination: Imagination | None = None
        for name in present:
            policy = load_policy(str(root / paths.policy(skill, params.seed, name)), device, made_by=MADE_BY[name])
            task = bar.add_task(f"evaluate {skill} {name}", total=cfg.episodes)
            start = time.perf_counter()
            result = evaluate_from_starts(envs, policy, featurizer, skill=skill, cfg=cfg, seed=params.seed,
                                          render_episodes=cfg.render_episodes, camera=camera,
                                          on_batch=lambda n, t=task: bar.advance(t, n))
            summary = {**result.summary(), "seconds": time.perf_counter() - start,
                       "per_episode_success": [bool(s) for s in result.successes]}
            if cfg.imagined_repeats > 0:
                imagination = imagination or skill_imagination(params.imagination, model, spec, skill, policy, root)
                torch.manual_seed(params.seed)
                imagined = imagine_from_real_starts(imagination, policy, result, cfg.imagined_repeats, cfg.max_steps)
                summary["imagination"] = imagination_calibration(result.successes, imagined.cpu().numpy())
                run.log_metrics({f"{name}/imagination/{k}": v for k, v in summary["imagination"].items()
                                 if isinstance(v, float)})
            if demo_modes is not None:
                labels, accuracy = demo_modes
                summary["modes"] = mode_coverage(RULES[skill].modes, rollout_modes(skill, result.observations,
                                                                                   result.successes), labels, accuracy)
                run.log_metrics({f"{name}/modes/{k}": v for k, v in (("between", summary["modes"]["between"]),
                                                                     *summary["modes"]["rollout_share"].items())
                                 if v is not None})
            metrics[name] = summary
            run.log_metrics({f"{name}/{k}": v for k, v in summary.items() if isinstance(v, (int, float))})
            with tempfile.TemporaryDirectory(prefix="diwa-eval-video-") as tmp:
                for i, frames in enumerate(result.frames):  # the first render_episodes episodes
                    run.log_image(rollout_strip(frames), f"rollouts/{name}_{i}.png")
                    video = _rollout_video(frames, Path(tmp) / f"{name}_{i}", outcome=result.successes[i])
                    run.log_artifact(video, "rollouts")
        if "base" in metrics and "finetuned" in metrics:
            metrics["difference"] = metrics["finetuned"]["success_rate"] - metrics["base"]["success_rate"]
            run.log_metrics({"difference": metrics["difference"]})
        for name in present:  # the evaluated state dicts, registered with their real-simulator success
            run.log_artifact(root / paths.policy(skill, params.seed, name), "policy")
        if "finetuned" in present and cfg.register_policy:
            version = register_policy(run.client, run_id=run.run_id, artifact_path="policy/finetuned.pt",
                                      name=f"diwa-{skill}", success_rate=metrics["finetuned"]["success_rate"],
                                      code_version=git_commit(root), tags={"diwa.skill": skill})
            metrics["registered"] = {"name": version.name, "version": version.version, "champion": version.champion}
            print(f"registered {version.name} v{version.version}" + (" (champion)" if version.champion else ""))
        write_json(root / paths.metrics("eval", key), metrics)


def demo_mode_labels(path: Path, env_name: str, skill: str,
                     obs_keys: Sequence[str]) -> tuple[list[str | None], float | None] | None:
    """The demos' recorded strategies and the recogniser's accuracy on the labelled ones (None without any);
    None where the recogniser does not apply (not PlayTable, or the rollouts do not observe proprio and scene)."""
    needed = {"proprio", "scene"}
    if env_name != "playtable" or skill not in RULES or not needed <= set(obs_keys):
        return None
    with EpisodeReader(path, kind="demos", skill=skill) as demos:
        labels = demos.strategies()
        labelled = [i for i, y in enumerate(labels) if y is not None] if needed <= set(demos.obs_keys) else []
        accuracy = recogniser_accuracy(skill, [demos.episode(i).obs for i in labelled], [labels[i] for i in labelled])
    return labels, accuracy


def imagine_from_real_starts(imagination: Imagination, policy: Any, result: EvalResult, repeats: int, max_steps: int,
                             act: Callable | None = None, replay: bool = False) -> torch.Tensor:
    """Imagined outcomes (repeats, N) from the real episodes' first frames: of the policy (or `act`, a ChunkFn),
    or with `replay` of each real episode's executed actions; episodes as long as the real ones may run."""
    device = policy.device
    feats = torch.from_numpy(np.stack(result.start_features)).to(device)  # (N, D)
    keys = imagination.state_keys
    states = (torch.from_numpy(np.stack([stack_state(o, keys) for o in result.start_obs])).to(device)
              if keys else None)  # (N, S)
    actions = [torch.from_numpy(a) for a in result.actions] if replay else None
    return imagination.successes(None if replay else (act or policy.act_batch), feats, states, repeats=repeats,
                                 max_episode_steps=max_steps, execute=policy.cfg.execute,
                                 obs_horizon=policy.cfg.obs_horizon, replay=actions)


if __name__ == "__main__":
    run_main(main)
