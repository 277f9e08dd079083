"""Stage train_classifier: one skill's latent success classifier → data/reward/<skill>.pt.

Positives are demo frames the oracle marks successful and play frames where the oracle says the
skill would have succeeded from one of the demonstrated starts; every other demo and play frame
is a negative. Held-out demo and play episodes give precision, recall, F1 and AUROC. Reward
fidelity in imagination: held-out demos and play windows are imagined open loop from their first
frame with their recorded actions, and the classifier's verdict on the imagined states is
compared with the oracle's on the real ones.

The classifier is the reward on imagined states, so by default (`classifier.imagined_stride`) it also
trains on the training episodes replayed open loop in imagination (play windows every N frames,
whole demos), each imagined frame labelled with the real frame's label; `imagined_val` holds its
precision, recall, F1 and AUROC on the held-out episodes imagined the same way.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.data.hdf5 import EpisodeReader, file_digest
from diwa.data.labels import oracle_labels
from diwa.reward import (LabelledFeatures, build_classifier, build_dataset, classification_metrics,
                         classifier_checkpoint, predict_probabilities, train_classifier)
from diwa.reward.imagined import imagined_frames
from diwa.tracking import stage_run
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import (WORLD_MODEL, parse_args, progress, repo_root, run_main, save_torch,
                           skill_argument, skill_spec, write_json)

PLAY_LATENTS = "data/latents/play.hdf5"



def _with_imagined(data: LabelledFeatures, featurizer: Featurizer, demos: list, play: list,
                   play_labels: list[np.ndarray], demo_episodes: list[int], play_episodes: list[int], window: int,
                   stride: int, latents: Sequence[str]) -> LabelledFeatures:
    """`data` plus the open-loop imagined windows of these demo and play episodes."""
    for how in latents:
        for source, episodes, labels, is_play in ((demos, demo_episodes, [d.success for d in demos], False),
                                                  (play, play_episodes, play_labels, True)):
            feats, ys, eps = imagined_frames(featurizer, [source[i].obs["features"] for i in episodes],
                                             [source[i].actions for i in episodes], [labels[i] for i in episodes],
                                             window=window, stride=stride, sample=how == "samples")
            data = data.with_imagined(feats, ys, [episodes[e] for e in eps], from_play=is_play)
    return data


def imagination_agreement(featurizer: Featurizer, classifier: torch.nn.Module, feats: list[np.ndarray],
                          actions: list[np.ndarray], labels: list[np.ndarray], device: torch.device,
                          sample: bool = False) -> dict:
    """Classifier on open-loop imagined states vs the oracle on the real ones: per frame and per episode."""
    frame_hits, frames, episode_hits, reached_real, reached_imagined = 0, 0, 0, 0, 0
    for f, a, y in zip(feats, actions, labels):
        imagined = featurizer.imagine(f[:1], a[None, :-1], sample=sample)[0]  # frames 1..T-1 from frame 0, (T-1, D)
        probs = predict_probabilities(classifier, torch.from_numpy(np.concatenate([f[:1], imagined])).to(device))
        verdict = probs.cpu().numpy() > 0.5
        frame_hits += int((verdict == y).sum())
        frames += len(y)
        episode_hits += int(verdict.any() == y.any())
        reached_real += int(y.any())
        reached_imagined += int(verdict.any())
    n = max(len(feats), 1)
    return {"frame_agreement": frame_hits / max(frames, 1), "episode_agreement": episode_hits / n,
            "episodes": len(feats), "oracle_success_episodes": reached_real,
            "imagined_success_episodes": reached_imagined}


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv, skill_argument("skill whose success to classify"))
    params = load_stage_params(args.params, ["env", "demos", "classifier", "tracking"], args.overrides)
    cfg, root, skill = params.classifier, repo_root(), args.skill
    spec = skill_spec(params.env.name, skill)
    device = resolve_device(params.device)
    torch.manual_seed(params.seed)
    rng = np.random.default_rng(params.seed)
    with EpisodeReader(root / f"data/demos/{skill}.hdf5", kind="demos", required_obs=["scene"]) as reader:
        demo_starts = np.stack([reader.episode(i).obs["scene"][0] for i in range(reader.num_episodes)])
    with EpisodeReader(root / f"data/latents/{skill}.hdf5", kind="latents", required_obs=["features"]) as reader:
        demos = list(reader)
    with EpisodeReader(root / PLAY_LATENTS, kind="latents", required_obs=["features", "scene"]) as reader:
        play = list(reader)
    play_labels = [oracle_labels(spec.skills[skill], p.obs["scene"], demo_starts) for p in play]
    train, val = build_dataset([d.obs["features"] for d in demos], [d.success for d in demos],
                               [p.obs["features"] for p in play], play_labels, rng,
                               val_fraction=cfg.val_fraction, play_negatives=cfg.play_negatives)
    feat_dim = demos[0].obs["features"].shape[1]
    featurizer = Featurizer(load_world_model(str(root / WORLD_MODEL), device)[0], device)
    val_demos = sorted({int(e) for e, p in zip(val.episode, val.from_play) if not p})
    val_play = sorted({int(e) for e, p in zip(val.episode, val.from_play) if p})
    window = params.demos.max_steps
    train_demos = sorted(set(range(len(demos))) - set(val_demos))
    train_play = sorted(set(range(len(play))) - set(val_play))
    if cfg.imagined_stride is not None:  # the reward's own input in fine-tuning: imagined states
        train = _with_imagined(train, featurizer, demos, play, play_labels, train_demos, train_play, window,
                               cfg.imagined_stride, cfg.imagined_latents)
    model = build_classifier(feat_dim, cfg)
    phash = params_hash(params, ["env", "demos", "classifier"])
    section = {"seed": params.seed, "device": params.device, "classifier": cfg.model_dump()}
    with stage_run("train_classifier", repo_root=root, cfg=params.tracking, params=section, skill=skill,
                   params_hash=phash) as run:
        with progress() as bar:
            task = bar.add_task(f"classifier {skill}", total=cfg.steps)

            def on_step(step: int, terms: dict[str, float]) -> None:
                bar.advance(task)
                if step % params.tracking.log_every == 0:
                    run.log_metrics({f"train/{k}": v for k, v in terms.items()}, step=step)

            summary = train_classifier(model, train, cfg, seed=params.seed, device=device, on_step=on_step)
        metrics: dict = {"train": train.summary(), "val_counts": val.summary(),
                         "loss_final": summary["loss_final"], "train_seconds": summary["seconds"],
                         "play_positive_frames": int(sum(int(y.sum()) for y in play_labels))}
        if len(val):
            metrics.update(classification_metrics(predict_probabilities(model, val.feats.to(device)).cpu(),
                                                   val.labels))
        empty = LabelledFeatures(val.feats[:0], val.labels[:0], val.episode[:0], val.from_play[:0])
        held_out = _with_imagined(empty, featurizer, demos, play, play_labels, val_demos, val_play, window,
                                  cfg.imagined_stride or window, ["modes", "samples"])
        if len(held_out):
            metrics["imagined_val"] = classification_metrics(
                predict_probabilities(model, held_out.feats.to(device)).cpu(), held_out.labels)
            metrics["imagined_val_counts"] = held_out.summary()
        # Reward fidelity in imagination, on the held-out episodes only, through modes and sampled latents.
        play_windows = [(i, s) for i in val_play for s in range(0, play[i].length - window + 1, window)]
        metrics["imagination"] = {}
        for latents in ("modes", "samples"):
            torch.manual_seed(params.seed + 1)
            tag = "" if latents == "modes" else "_sampled"
            metrics["imagination"]["demos" + tag] = imagination_agreement(
                featurizer, model, [demos[i].obs["features"] for i in val_demos],
                [demos[i].actions for i in val_demos], [demos[i].success for i in val_demos], device,
                sample=latents == "samples")
            metrics["imagination"]["play" + tag] = imagination_agreement(
                featurizer, model, [play[i].obs["features"][s: s + window] for i, s in play_windows],
                [play[i].actions[s: s + window] for i, s in play_windows],
                [play_labels[i][s: s + window] for i, s in play_windows], device, sample=latents == "samples")
        out = root / f"data/reward/{skill}.pt"
        save_torch(classifier_checkpoint(model, cfg, feat_dim,
                                         extra={"world_model_digest": file_digest(root / WORLD_MODEL)}), out)
        write_json(root / f"data/metrics/classifier/{skill}.json", metrics)
        run.log_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float))})
        run.log_metrics({f"imagined_val/{k}": v for k, v in metrics.get("imagined_val", {}).items()})
        for part, agreement in metrics["imagination"].items():
            run.log_metrics({f"imagination/{part}/{k}": v for k, v in agreement.items()})


if __name__ == "__main__":
    run_main(main)
