"""Stage train_classifier: one skill's latent success classifier → data/reward/<skill>.pt.

Positives are demo frames the oracle marks successful and play frames where the oracle says the
skill would have succeeded from one of the demonstrated starts; every other demo and play frame
is a negative. Held-out demo and play episodes give precision, recall, F1 and AUROC. Reward
fidelity in imagination: held-out demos and play windows are imagined open loop from their first
frame with their recorded actions, and the classifier's verdict on the imagined states is
compared with the oracle's on the real ones.

By default it trains on posterior (filtered) features only, as in the paper: the default imagination
(imagination.dynamics: state) feeds it posterior features of the imagined frames. With
`classifier.imagined_stride` N (for imagination.dynamics: rssm) it also trains on the training
episodes replayed open loop in the RSSM's prior (play windows every N frames, whole demos), each
imagined frame labelled with the real frame's label; `imagined_val` holds its precision, recall, F1
and AUROC on the held-out episodes imagined the same way.

With `classifier.condition_on_start` the classifier also reads the episode's start feature, as the
oracles judge a scene against its start: demo frames are paired with the demo's first frame, play
frames with the first frame of every window (demos.max_steps long, every imagined_stride frames)
that holds them, and each pair is labelled by the oracle from that start; imagined windows likewise.
With `classifier.decoded_keys` the classifier reads the world model's decoded predictions of those
observation keys instead of the latent features.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch

from diwa import paths
from diwa.config import load_stage_params, params_hash, resolve_device
from diwa.data.hdf5 import EpisodeReader, file_digest
from diwa.data.labels import oracle_labels
from diwa.envs import oracle_keys, oracle_view
from diwa.reward import (LabelledFeatures, build_classifier, build_dataset, classification_metrics,
                         classifier_checkpoint, predict_probabilities, train_classifier)
from diwa.reward.classifier import decoded_view
from diwa.reward.imagined import imagined_frames, window_starts
from diwa.tracking import stage_run
from diwa.world_model.featurizer import Featurizer
from diwa.world_model.train import load_world_model
from stages.common import (parse_args, progress, repo_root, run_main, save_torch, skill_argument, skill_spec,
                           write_json)


def _paired(feats: np.ndarray, start: np.ndarray | None) -> np.ndarray:
    """Classifier inputs: features (T, D), with the start feature (D,) beside every row when given → (T, 2D)."""
    return feats if start is None else np.concatenate([feats, np.broadcast_to(start, feats.shape)], 1)


def _start_windows(feats: list[np.ndarray], scenes: list[np.ndarray], skill, window: int,
                   stride: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per episode: every window of its frames beside the window's first frame, labelled by the oracle from there."""
    inputs, labels = [], []
    for f, sc in zip(feats, scenes):
        windows = window_starts(len(f), window, stride) or [(0, len(f))]
        inputs.append(np.concatenate([_paired(f[s: s + n], f[s]) for s, n in windows]))
        labels.append(np.concatenate([oracle_labels(skill, sc[s: s + n], sc[s: s + 1]) for s, n in windows]))
    return inputs, labels


def _with_imagined(data: LabelledFeatures, featurizer: Featurizer, sources: list[tuple], window: int, stride: int,
                   latents: Sequence[str], view: Callable[[np.ndarray], np.ndarray],
                   skill=None) -> LabelledFeatures:
    """`data` plus the open-loop imagined windows of these episodes, as `view` shows them to the classifier;
    `skill` given: start-conditioned inputs.

    `sources` holds (feats, actions, scenes, labels, episodes, from_play) per source, lists indexed by episode.
    """
    for how in latents:
        for feats, actions, scenes, labels, episodes, is_play in sources:
            imagined, ys, eps, starts = imagined_frames(
                featurizer, [feats[i] for i in episodes], [actions[i] for i in episodes], [labels[i] for i in episodes],
                window=window, stride=stride, sample=how == "samples")
            imagined = [view(x) for x in imagined]
            if skill is not None:  # the window's first frame is the imagined episode's start
                origin = [(episodes[e], s) for e, s in zip(eps, starts)]
                imagined = [_paired(x, view(feats[i][s: s + 1])[0]) for x, (i, s) in zip(imagined, origin)]
                ys = [oracle_labels(skill, scenes[i][s + 1: s + 1 + len(y)], scenes[i][s: s + 1])
                      for y, (i, s) in zip(ys, origin)]
            data = data.with_imagined(imagined, ys, [episodes[e] for e in eps], from_play=is_play)
    return data


def imagination_agreement(featurizer: Featurizer, classifier: torch.nn.Module, feats: list[np.ndarray],
                          actions: list[np.ndarray], labels: list[np.ndarray], device: torch.device,
                          sample: bool = False, view: Callable[[np.ndarray], np.ndarray] = lambda x: x) -> dict:
    """Classifier on open-loop imagined states vs the oracle on the real ones: per frame and per episode."""
    frame_hits, frames, episode_hits, reached_real, reached_imagined = 0, 0, 0, 0, 0
    for f, a, y in zip(feats, actions, labels):
        imagined = featurizer.imagine(f[:1], a[None, :-1], sample=sample)[0]  # frames 1..T-1 from frame 0, (T-1, D)
        frames_t = torch.from_numpy(view(np.concatenate([f[:1], imagined])))  # (T, D or S)
        probs = predict_probabilities(classifier, classifier.inputs(frames_t, frames_t[0]).to(device))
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
    device = resolve_device(params.device, params.matmul_precision)
    torch.manual_seed(params.seed)
    rng = np.random.default_rng(params.seed)
    keys = oracle_keys(spec)  # what the oracle reads ("scene" of PlayTable): its "scenes" are these concatenated
    with EpisodeReader(root / paths.demos(skill), kind="demos", skill=skill, required_obs=list(keys)) as reader:
        demo_scenes = [oracle_view(reader.episode(i).obs, keys) for i in range(reader.num_episodes)]
    with EpisodeReader(root / paths.latents(skill), kind="latents", skill=skill, required_obs=["features"]) as reader:
        demos = list(reader)
    if [len(s) for s in demo_scenes] != [d.length for d in demos]:
        raise ValueError(f"{paths.latents(skill)} does not match {paths.demos(skill)} episode for episode: "
                         "re-run encode_demos")
    with EpisodeReader(root / paths.PLAY_LATENTS, kind="latents", required_obs=["features", *keys]) as reader:
        play = list(reader)
    oracle = spec.skills[skill]
    play_scenes = [oracle_view(p.obs, keys) for p in play]
    play_labels = [oracle_labels(oracle, scenes, np.stack([s[0] for s in demo_scenes])) for scenes in play_scenes]
    demo_feats, play_feats = [d.obs["features"] for d in demos], [p.obs["features"] for p in play]
    featurizer = Featurizer(load_world_model(str(root / paths.WORLD_MODEL), device, made_by="train_world_model")[0],
                            device)

    def view(feats: np.ndarray) -> np.ndarray:  # what the classifier reads of features (T, D)
        if cfg.decoded_keys is None:
            return feats
        with torch.no_grad():
            return decoded_view(featurizer.model, torch.from_numpy(feats).to(device), cfg.decoded_keys).cpu().numpy()

    demo_seen, play_seen = [view(f) for f in demo_feats], [view(f) for f in play_feats]
    window = params.demos.max_steps
    conditioned = oracle if cfg.condition_on_start else None  # the oracle that labels frames from their start
    if conditioned is None:
        demo_inputs, demo_labels, play_inputs, play_inputs_labels = demo_seen, [d.success for d in demos], \
            play_seen, play_labels
    else:  # a demo from its first frame; play in windows from each window's first frame
        demo_inputs, demo_labels = _start_windows(demo_seen, demo_scenes, oracle, max(map(len, demo_feats)), 1)
        play_inputs, play_inputs_labels = _start_windows(play_seen, play_scenes, oracle, window,
                                                         cfg.imagined_stride or window)
    train, val = build_dataset(demo_inputs, demo_labels, play_inputs, play_inputs_labels, rng,
                               val_fraction=cfg.val_fraction, play_negatives=cfg.play_negatives)
    feat_dim = demo_seen[0].shape[1]
    val_demos = sorted({int(e) for e, p in zip(val.episode, val.from_play) if not p})
    val_play = sorted({int(e) for e, p in zip(val.episode, val.from_play) if p})
    train_demos = sorted(set(range(len(demos))) - set(val_demos))
    train_play = sorted(set(range(len(play))) - set(val_play))

    def sources(demo_episodes: list[int], play_episodes: list[int]) -> list[tuple]:
        return [(demo_feats, [d.actions for d in demos], demo_scenes, [d.success for d in demos], demo_episodes, False),
                (play_feats, [p.actions for p in play], play_scenes, play_labels, play_episodes, True)]

    if cfg.imagined_stride is not None:  # the reward's own input in fine-tuning: imagined states
        train = _with_imagined(train, featurizer, sources(train_demos, train_play), window, cfg.imagined_stride,
                               cfg.imagined_latents, view, conditioned)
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
                         "play_positive_frames": int(sum(int(y.sum()) for y in play_inputs_labels))}
        if len(val):
            metrics.update(classification_metrics(predict_probabilities(model, val.feats.to(device)).cpu(),
                                                   val.labels))
        empty = LabelledFeatures(val.feats[:0], val.labels[:0], val.episode[:0], val.from_play[:0])
        held_out = _with_imagined(empty, featurizer, sources(val_demos, val_play), window,
                                  cfg.imagined_stride or window, ["modes", "samples"], view, conditioned)
        if len(held_out):
            metrics["imagined_val"] = classification_metrics(
                predict_probabilities(model, held_out.feats.to(device)).cpu(), held_out.labels)
            metrics["imagined_val_counts"] = held_out.summary()
        # Reward fidelity in imagination, on the held-out episodes only, through modes and sampled latents.
        play_windows = [(i, s) for i in val_play for s in range(0, play[i].length - window + 1, window)]
        window_labels = [play_labels[i][s: s + window] if conditioned is None else
                         oracle_labels(oracle, play_scenes[i][s: s + window], play_scenes[i][s: s + 1])
                         for i, s in play_windows]
        metrics["imagination"] = {}
        for latents in ("modes", "samples"):
            torch.manual_seed(params.seed + 1)
            tag = "" if latents == "modes" else "_sampled"
            metrics["imagination"]["demos" + tag] = imagination_agreement(
                featurizer, model, [demo_feats[i] for i in val_demos],
                [demos[i].actions for i in val_demos], [demos[i].success for i in val_demos], device,
                sample=latents == "samples", view=view)
            metrics["imagination"]["play" + tag] = imagination_agreement(
                featurizer, model, [play_feats[i][s: s + window] for i, s in play_windows],
                [play[i].actions[s: s + window] for i, s in play_windows], window_labels, device,
                sample=latents == "samples", view=view)
        out = root / paths.classifier(skill)
        save_torch(classifier_checkpoint(model, cfg, feat_dim,
                                         extra={"world_model_digest": file_digest(root / paths.WORLD_MODEL)}), out)
        write_json(root / paths.metrics("classifier", skill), metrics)
        run.log_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float))})
        run.log_metrics({f"imagined_val/{k}": v for k, v in metrics.get("imagined_val", {}).items()})
        for part, agreement in metrics["imagination"].items():
            run.log_metrics({f"imagination/{part}/{k}": v for k, v in agreement.items()})


if __name__ == "__main__":
    run_main(main)
