"""Guards: a NaN/Inf loss stops every training loop; damaged or non-finite checkpoints are refused in one line."""
from __future__ import annotations

import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np
import pytest
import torch

from diwa.config import ClassifierConfig, FinetuneConfig, PolicyConfig, WorldModelConfig
from diwa.data.hdf5 import Episode
from diwa.data.sequences import SequenceSampler
from diwa.guards import CheckpointError, NonFiniteError, check_finite_loss, check_finite_params
from diwa.policy import build_policy, load_policy, policy_checkpoint, train_policy
from diwa.reward import build_classifier, build_dataset, classifier_checkpoint, load_classifier, train_classifier
from diwa.rl.ppo import DiffusionPPO
from diwa.world_model.dynamics import ChunkDynamics, dynamics_checkpoint, load_dynamics, train_chunk_dynamics
from diwa.world_model.train import (WorldModelTrainer, build_world_model, fit_normalizers, load_world_model,
                                    model_checkpoint)

TINY_WM = WorldModelConfig(deter=16, stoch=2, classes=2, hidden=16, cnn_depth=4, batch=4, seq_len=8, steps=10)
TINY_POLICY = PolicyConfig(hidden=[16], time_dim=8, denoising_steps=4, chunk=2, execute=2, epochs=2, batch=16)
TINY_CLASSIFIER = ClassifierConfig(embed=[16], head=[16], embed_dim=8, steps=20, batch=16, decoded_keys=None,
                                   condition_on_start=False)
SHAPES = {"proprio": (2,), "scene": (3,)}


pytestmark = pytest.mark.usefixtures("one_thread")  # conftest.py


def _episodes(n: int = 3, length: int = 20) -> list[Episode]:
    rng = np.random.default_rng(0)
    return [Episode(obs={"proprio": rng.normal(size=(length, 2)).astype(np.float32),
                         "scene": np.full((length, 3), i, np.float32)},
                    actions=rng.uniform(-1, 1, (length, 2)).astype(np.float32), states=np.zeros((length, 1)))
            for i in range(n)]


def _trainer(lr: float = 1e-3) -> tuple[WorldModelTrainer, SequenceSampler]:
    torch.manual_seed(0)
    cfg = TINY_WM.model_copy(update={"lr": lr, "lr_final": lr})
    model = build_world_model(SHAPES, 2, cfg)
    episodes = _episodes()
    fit_normalizers(model, episodes)
    return WorldModelTrainer(model, cfg, torch.device("cpu")), SequenceSampler(episodes, 8, np.random.default_rng(0))


def _nan(x: torch.Tensor) -> torch.Tensor:
    return x * float("nan")


# ---------------------------------------------------------------- training stops on a NaN/Inf loss


def test_check_finite_loss_names_the_term_and_step() -> None:
    check_finite_loss("model", 3, {"a": torch.tensor(1.0), "b": 2.0})  # finite: nothing happens
    with pytest.raises(NonFiniteError, match=r"^model: loss b is inf at step 3 \(lower x\.lr\?\)$"):
        check_finite_loss("model", 3, {"a": torch.tensor(1.0), "b": torch.tensor(float("inf"))}, "lower x.lr?")
    with pytest.raises(NonFiniteError, match=r"^model: loss is nan at step 7$"):
        check_finite_loss("model", 7, {"loss": float("nan")})


def test_world_model_stops_on_a_nan_loss_term(monkeypatch: pytest.MonkeyPatch) -> None:
    trainer, sampler = _trainer()
    loss_fn = trainer.model.loss

    def nan_scene(*args: Any, **kwargs: Any):
        loss, terms, post = loss_fn(*args, **kwargs)
        return loss, {**terms, "recon_scene": _nan(terms["recon_scene"])}, post

    trainer.train_step(sampler.sample(4))
    monkeypatch.setattr(trainer.model, "loss", nan_scene)
    with pytest.raises(NonFiniteError, match=r"^world model: loss recon_scene is nan at step 2 "
                                             r"\(lower world_model\.lr\?\)$"):
        trainer.train_step(sampler.sample(4))


def test_world_model_at_a_huge_lr_stops_in_one_line() -> None:
    trainer, sampler = _trainer(lr=1e6)
    with pytest.raises(NonFiniteError, match=r"^world model: (loss \w+ is (nan|inf)|non-finite values in the forward "
                                             r"pass) at step \d+ \(lower world_model\.lr\?\)$"):
        for _ in range(10):
            trainer.train_step(sampler.sample(4))


def test_dynamics_at_a_huge_lr_stops_and_the_stage_exits_2(capsys: pytest.CaptureFixture) -> None:
    from stages.common import run_main

    rng = np.random.default_rng(0)
    states = [rng.normal(size=(20, 3)).astype(np.float32) for _ in range(3)]
    actions = [rng.normal(size=(20, 2)).astype(np.float32) for _ in range(3)]
    with pytest.raises(SystemExit) as exit_info:
        run_main(lambda argv: train_chunk_dynamics(states, actions, 2, steps=20, batch=16, lr=1e6, hidden=16,
                                                   layers=2, seed=4))
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert err.count("\n") == 1 and err.startswith("error: dynamics (seed 4): loss mse is ")
    assert err.endswith(" (lower dynamics.lr?)\n")


def test_classifier_stops_on_a_nan_loss(monkeypatch: pytest.MonkeyPatch) -> None:
    import diwa.reward.train as reward_train

    rng = np.random.default_rng(0)
    feats = [rng.normal(size=(20, 8)).astype(np.float32) for _ in range(4)]
    train, _ = build_dataset(feats, [np.arange(20) > 12 for _ in feats], [], [], rng, val_fraction=0.0)
    real = reward_train.classifier_loss

    def nan_after_two(model, f, y, **kw):
        loss, terms = real(model, f, y, **kw)
        nan_after_two.calls += 1
        return (loss, terms) if nan_after_two.calls < 3 else (_nan(loss), {**terms, "ce": _nan(terms["ce"])})

    nan_after_two.calls = 0
    monkeypatch.setattr(reward_train, "classifier_loss", nan_after_two)
    with pytest.raises(NonFiniteError, match=r"^classifier: loss ce is nan at step 3 \(lower classifier\.lr\?\)$"):
        train_classifier(build_classifier(8, TINY_CLASSIFIER), train, TINY_CLASSIFIER, seed=0)


def test_policy_at_a_huge_lr_stops_before_anything_is_returned() -> None:
    cfg = TINY_POLICY.model_copy(update={"lr": 1e6, "lr_final": 1e6, "epochs": 5})
    cond, actions = torch.randn(64, 1, 6).numpy(), torch.rand(64, 2, 3).numpy()
    with pytest.raises(NonFiniteError, match=r"^policy: loss is (nan|inf) at step \d+ \(lower policy\.lr\?\)$"):
        train_policy(build_policy(cfg, 6, 3, seed=0), cond, actions, cfg, seed=0)


def test_ppo_stops_on_a_nan_value_or_policy_loss() -> None:
    policy = build_policy(TINY_POLICY, 4, 2, seed=0)
    policy.fit_normalizers(torch.randn(64, 1, 4), torch.rand(64, 2, 2) * 2 - 1)
    ppo = DiffusionPPO(policy, FinetuneConfig(ft_denoising_steps=2, critic_hidden=[8], minibatch=16, update_epochs=1))
    cond = torch.randn(8, 1, 4)
    sample = ppo.sample(cond, torch.Generator().manual_seed(0))
    finite, nan = torch.zeros(8), torch.full((8,), float("nan"))
    with pytest.raises(NonFiniteError, match=r"^fine-tuning: loss value is nan at step 1 "
                                             r"\(lower finetune\.critic_lr\?\)$"):
        ppo.update(cond, sample.chain, sample.log_probs, finite, nan)
    with pytest.raises(NonFiniteError, match=r"^fine-tuning: loss policy is nan at step 2 "
                                             r"\(lower finetune\.actor_lr\?\)$"):
        ppo.update(cond, sample.chain, sample.log_probs, nan, finite)


def test_check_finite_params_names_the_weight() -> None:
    net = torch.nn.Sequential(torch.nn.Linear(2, 2))
    check_finite_params("policy", net)
    with torch.no_grad():
        net[0].bias[1] = float("-inf")
    with pytest.raises(NonFiniteError, match=r"^policy: weight 0\.bias holds -inf after training \(lower p\.lr\?\)$"):
        check_finite_params("policy", net, "lower p.lr?")


# ---------------------------------------------------------------- loaders refuse damaged and non-finite files


def _world_model_file(path: Path, nan: bool = False) -> None:
    model = build_world_model(SHAPES, 2, TINY_WM)
    if nan:
        with torch.no_grad():
            next(model.parameters())[0] = float("nan")
    torch.save(model_checkpoint(model, TINY_WM, 2), path)


def _dynamics_file(path: Path, nan: bool = False) -> None:
    model = ChunkDynamics(3, 2, 2, hidden=8, layers=1)  # unfitted: its ±inf state bounds are allowed
    if nan:
        with torch.no_grad():
            model.net[0].weight[0, 0] = float("nan")
    torch.save(dynamics_checkpoint(model, ["proprio"]), path)


def _policy_file(path: Path, nan: bool = False) -> None:
    policy = build_policy(TINY_POLICY, 4, 2, seed=0)
    if nan:
        with torch.no_grad():
            next(policy.parameters())[0] = float("nan")
    torch.save(policy_checkpoint(policy, TINY_POLICY, 4, 2), path)


def _classifier_file(path: Path, nan: bool = False) -> None:
    model = build_classifier(8, TINY_CLASSIFIER)
    if nan:
        with torch.no_grad():
            next(model.parameters())[0] = float("nan")
    torch.save(classifier_checkpoint(model, TINY_CLASSIFIER, 8), path)


LOADERS: dict[str, tuple[Callable[..., Any], Callable[[Path, bool], None], str]] = {
    "world_model": (load_world_model, _world_model_file, "train_world_model"),
    "dynamics": (load_dynamics, _dynamics_file, "train_dynamics"),
    "policy": (load_policy, _policy_file, "finetune"),
    "classifier": (load_classifier, _classifier_file, "train_classifier"),
}


def _damage(path: Path, how: str) -> str:
    """Damage a real checkpoint file in place; returns what the loader should say about it."""
    data = path.read_bytes()
    if how == "missing":
        path.unlink()
        return "no such file; run {} first"
    path.write_bytes({"truncated": data[: len(data) // 2], "empty": b"", "garbage": b"not a checkpoint\n" * 8}[how])
    return {"truncated": "truncated or corrupt checkpoint; re-run {}", "empty": "empty file; re-run {}",
            "garbage": "not a torch checkpoint; re-run {}"}[how]


@pytest.mark.parametrize("how", ["missing", "truncated", "empty", "garbage"])
@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_loaders_turn_a_damaged_file_into_one_line(tmp_path: Path, kind: str, how: str) -> None:
    load, write, made_by = LOADERS[kind]
    path = tmp_path / f"{kind}.pt"
    write(path, False)
    load(str(path), "cpu", made_by=made_by)  # the intact file loads
    expected = _damage(path, how).format(made_by)
    with pytest.raises(CheckpointError) as info:
        load(str(path), "cpu", made_by=made_by)
    assert str(info.value) == f"{path}: {expected}"


@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_loaders_refuse_non_finite_weights(tmp_path: Path, kind: str) -> None:
    load, write, made_by = LOADERS[kind]
    path = tmp_path / f"{kind}.pt"
    write(path, True)
    with pytest.raises(CheckpointError, match=rf"^{path}: non-finite weights \(\S+ holds nan\); re-run {made_by}$"):
        load(str(path), "cpu", made_by=made_by)


def test_loader_of_another_kind_of_checkpoint_says_so(tmp_path: Path) -> None:
    _dynamics_file(tmp_path / "dynamics.pt")
    with pytest.raises(CheckpointError, match=r"dynamics\.pt: not a world model checkpoint \(no 'config'\); "
                                              r"re-run train_world_model$"):
        load_world_model(str(tmp_path / "dynamics.pt"), made_by="train_world_model")
    with pytest.raises(CheckpointError, match=r"^\S+: no such file$"):  # no stage named: no hint
        load_policy(tmp_path / "base.pt")


# ---------------------------------------------------------------- the registry never gets a non-finite policy


class _Registry:
    """The MlflowClient calls register_policy makes: one run whose artifact is a local file; records registrations."""

    def __init__(self, artifact: Path) -> None:
        self.artifact, self.versions = artifact, []

    def get_run(self, run_id: str) -> Any:
        return SimpleNamespace(info=SimpleNamespace(artifact_uri="file:///artifacts"))

    def list_artifacts(self, run_id: str, folder: str | None) -> list[Any]:
        return [SimpleNamespace(path="policy/finetuned.pt")]

    def download_artifacts(self, run_id: str, path: str, dst: str) -> str:
        return shutil.copy(self.artifact, dst)

    def create_registered_model(self, name: str, description: str) -> None:
        pass

    def get_model_version_by_alias(self, name: str, alias: str) -> Any:
        from mlflow.exceptions import MlflowException

        raise MlflowException("no champion yet")

    def create_model_version(self, name: str, **kwargs: Any) -> Any:
        self.versions.append(name)
        return SimpleNamespace(version=len(self.versions))

    def set_registered_model_alias(self, name: str, alias: str, version: Any) -> None:
        pass


@pytest.mark.parametrize("nan", [False, True])
def test_register_policy_refuses_a_non_finite_checkpoint(tmp_path: Path, nan: bool) -> None:
    from diwa.compare import CompareError, register_policy

    _policy_file(tmp_path / "finetuned.pt", nan)
    registry = _Registry(tmp_path / "finetuned.pt")

    def register() -> Any:
        return register_policy(registry, run_id="r1", artifact_path="policy/finetuned.pt", name="diwa-open_drawer",
                               success_rate=0.5, code_version="abc")

    if not nan:
        assert register().champion and registry.versions == ["diwa-open_drawer"]
        return
    with pytest.raises(CompareError, match=r"^run r1 artifact 'policy/finetuned\.pt' holds non-finite weights "
                                           r"\(state_dict\.\S+ holds nan\); not registered$"):
        register()
    assert registry.versions == []


# ---------------------------------------------------------------- a damaged resume checkpoint is set aside


def _resume_file(path: Path, trainer: WorldModelTrainer, key: str, nan: bool = False) -> None:
    state = {**trainer.state_dict(), "resume_key": key, "sampler_rng": {}, "torch_rng": torch.get_rng_state()}
    if nan:
        state["model"] = {k: _nan(v) if v.is_floating_point() else v for k, v in state["model"].items()}
    torch.save(state, path)


@pytest.mark.parametrize("how", ["truncated", "garbage", "nan"])
def test_a_damaged_resume_checkpoint_is_set_aside(tmp_path: Path, capsys: pytest.CaptureFixture, how: str) -> None:
    from stages.train_world_model import _resume_state

    trainer, _ = _trainer()
    path = tmp_path / "world_model.pt"
    _resume_file(path, trainer, "k", nan=how == "nan")
    problem = "non-finite weights" if how == "nan" else _damage(path, how).split(";")[0]
    assert _resume_state(path, "cpu", trainer, "k") is None
    assert not path.exists() and (tmp_path / "world_model.pt.corrupt").exists()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"warning: data/checkpoints/world_model.pt: {problem}")
    assert err.endswith("; set aside as world_model.pt.corrupt, training from step 0\n")
    assert trainer.step == 0


def test_an_intact_resume_checkpoint_is_used_or_ignored(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from stages.train_world_model import _resume_state

    trainer, sampler = _trainer()
    trainer.train_step(sampler.sample(4))
    path = tmp_path / "world_model.pt"
    _resume_file(path, trainer, "k")
    state = _resume_state(path, "cpu", trainer, "k")
    assert state is not None and state["step"] == 1
    assert _resume_state(path, "cpu", trainer, "other params") is None
    assert path.exists() and "ignoring" in capsys.readouterr().out


class _Payload:
    """Not a tensor: a weights_only load must refuse to rebuild it."""


def test_zeroed_bytes_inside_a_tensor_fail_the_checksum_and_a_pickled_object_is_refused(tmp_path: Path) -> None:
    from diwa.guards import CheckpointError, read_checkpoint

    weights = torch.arange(4096, dtype=torch.float32)
    path = tmp_path / "ckpt.pt"
    torch.save({"state_dict": {"w": weights}}, path)
    blob = bytearray(path.read_bytes())
    at = bytes(blob).index(weights.numpy().tobytes()[:64])
    blob[at + 512: at + 1536] = bytes(1024)  # what a bad sector does: the zip still opens, the values are wrong
    path.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match=r"fails its checksum\); re-run pretrain_policy"):
        read_checkpoint(path, made_by="pretrain_policy")
    torch.save({"state_dict": {"w": weights}, "extra": _Payload()}, path)
    with pytest.raises(CheckpointError, match="refused, holds Python objects other than tensors"):
        read_checkpoint(path, made_by="pretrain_policy")
