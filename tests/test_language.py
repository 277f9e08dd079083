"""The language planner (LAD) on toys: windows, instruction sampling, following an instruction, CFG, checkpoints."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from diwa.config import LanguageConfig
from diwa.guards import CheckpointError
from diwa.language.instructions import HELDOUT, TRAIN, all_instructions, instructions
from diwa.language.planner import LatentPlanner
from diwa.imagination import DreamStep, ImaginedEnv
from diwa.language.envs import InstructedEnvs
from diwa.language.flat import fit_on_rows
from diwa.language.train import InstructionSampler, load_planner, plan_windows, planner_checkpoint, train_planner

SKILLS = ["open_drawer", "close_drawer", "move_slider_left", "move_slider_right",
          "turn_on_lightbulb", "turn_off_lightbulb", "turn_on_led", "turn_off_led"]


def test_instruction_sets_are_large_and_apart():
    for skill in SKILLS:
        assert len(instructions(skill, "train")) >= 10 and len(instructions(skill, "heldout")) >= 5
        assert not set(TRAIN[skill]) & set(HELDOUT[skill])
    every = [t for _, t in all_instructions(SKILLS)] + [t for _, t in all_instructions(SKILLS, "heldout")]
    assert len(every) == len(set(every)), "a phrasing serves two skills"
    with pytest.raises(KeyError, match="no instructions"):
        instructions("fly")
    with pytest.raises(ValueError, match="unknown instruction split"):
        instructions("open_drawer", "test")  # type: ignore[arg-type]


def test_an_env_gives_its_own_instructions():
    from dataclasses import replace

    from diwa.envs import get_env_spec
    from diwa.envs.contract import check_spec
    from diwa.errors import ConfigError

    spec = get_env_spec("playtable")
    assert set(spec.instructions) == set(SKILLS) and instructions("open_drawer", table=spec.instructions) == TRAIN["open_drawer"]
    table = {"open_drawer": {"train": ("pull it",), "heldout": ("yank it",)}}
    assert all_instructions(["open_drawer"], "heldout", table) == [("open_drawer", "yank it")]
    with pytest.raises(KeyError, match="no instructions for skill 'close_drawer'"):
        all_instructions(["close_drawer"], table=table)
    with pytest.raises(ConfigError, match="instructions for 'fly', not one of its skills"):
        check_spec(replace(spec, instructions={"fly": {"train": ("fly",), "heldout": ("soar",)}}))
    with pytest.raises(ConfigError, match=r"instructions\['open_drawer'\]\['heldout'\] must be non-empty"):
        check_spec(replace(spec, instructions={"open_drawer": {"train": ("pull it",)}}))


def test_plan_windows_pad_at_the_end():
    feats = np.arange(4, dtype=np.float32)[:, None]  # T+1 = 4 frames, D = 1
    actions = np.arange(3, dtype=np.float32)[:, None] * 10  # T = 3
    w = plan_windows([(1, feats, actions)], horizon=3)
    assert w.state[:, 0].tolist() == [0, 1, 2]
    assert w.next_features[0, :, 0].tolist() == [1, 2, 3] and w.next_features[2, :, 0].tolist() == [3, 3, 3]
    assert w.actions[1, :, 0].tolist() == [10, 20, 20] and w.skill.tolist() == [1, 1, 1]
    with pytest.raises(ValueError, match="episode 0"):
        plan_windows([(0, feats[:2], actions)], horizon=2)


def test_instruction_sampler_draws_only_the_skills_phrasings():
    tokens = torch.arange(5, dtype=torch.float32)[:, None, None].expand(5, 2, 3)  # row i is all i
    mask = torch.ones(5, 2, dtype=torch.bool)
    sampler = InstructionSampler(tokens, mask, [[0, 1], [2, 3, 4]])
    skill = torch.tensor([0] * 200 + [1] * 200)
    got, _ = sampler(skill, torch.Generator().manual_seed(0))
    rows = got[:, 0, 0].long()
    assert set(rows[:200].tolist()) == {0, 1} and set(rows[200:].tolist()) == {2, 3, 4}
    noisy, _ = InstructionSampler(tokens, mask, [[0, 1], [2, 3, 4]], noise=2.0)(skill, torch.Generator().manual_seed(0))
    offset = noisy - got  # the same rows are drawn first; the noise comes on top
    assert abs(offset.mean().item()) < 0.1 and offset.std().item() == pytest.approx(2.0, rel=0.05)


def _toy(seed: int = 0):
    """Two skills from the same states: skill 0's demos push action +1, skill 1's push -1; the state moves with it."""
    rng = np.random.default_rng(seed)
    episodes = []
    for skill, sign in ((0, 1.0), (1, -1.0)):
        for _ in range(20):
            start = rng.normal(size=6).astype(np.float32)
            actions = np.full((6, 2), sign, np.float32) + 0.05 * rng.normal(size=(6, 2)).astype(np.float32)
            feats = start + np.cumsum(np.concatenate([np.zeros((1, 2)), actions]), 0).repeat(3, 1)[:, :6] * 0.3
            episodes.append((skill, feats.astype(np.float32), actions))
    tokens = torch.zeros(2, 3, 8)
    tokens[0, :, 0], tokens[1, :, 1] = 1.0, 1.0  # two distinct "instructions"
    mask = torch.ones(2, 3, dtype=torch.bool)
    return plan_windows(episodes, horizon=4), tokens, mask


CFG = LanguageConfig(horizon=4, execute=2, plan_state_dim=3, model_dim=64, unet_dims=[16, 32], text_dim=16, heads=2,
                     time_dim=8, denoising_steps=10, ddim_steps=5, epochs=100, batch=32, lr=3e-3, lr_final=1e-4,
                     cond_drop=0.1)


def test_planner_follows_the_instruction_and_guidance_sharpens_it():
    windows, tokens, mask = _toy()
    torch.manual_seed(0)
    planner = LatentPlanner(CFG, feature_dim=6, action_dim=2, token_dim=8)
    out = train_planner(planner, windows, InstructionSampler(tokens, mask, [[0], [1]]), CFG, seed=0)
    assert out["losses"][-1] < out["losses"][0] / 2
    state = torch.as_tensor(windows.state[::6][:32])  # episodes' first frames: the same for both skills
    means = {}
    for w in (0.0, 1.0, 2.0):
        for skill in (0, 1):
            acts, plan = planner.sample(state, tokens[[skill] * 32], mask[[skill] * 32], guidance=w,
                                        generator=torch.Generator().manual_seed(1))
            assert acts.shape == (32, 4, 2) and plan.shape == (32, 4, 3)
            means[w, skill] = acts.mean().item()
    assert means[1.0, 0] > 0.6 and means[1.0, 1] < -0.6, means
    assert means[0.0, 0] == means[0.0, 1], "w = 0 must ignore the instruction"
    assert means[2.0, 0] - means[2.0, 1] >= means[1.0, 0] - means[1.0, 1] - 0.05, means
    act = planner.bind(tokens[[1, 0]], mask[[1, 0]], guidance=1.0)
    chunk = act(windows.state[:2, None])  # (2, H, A)
    assert chunk.shape == (2, 4, 2) and chunk[0].mean() < 0 < chunk[1].mean()


@pytest.mark.parametrize("backbone", ["transformer", "unet"])
def test_plan_denoisers_read_the_text_and_ignore_its_padding(backbone):
    cfg = CFG.model_copy(update={"backbone": backbone})
    torch.manual_seed(0)
    planner = LatentPlanner(cfg, feature_dim=6, action_dim=2, token_dim=8)
    x, t, state = torch.randn(2, 4, 5), torch.tensor([3, 3]), torch.randn(2, 6)
    text = torch.randn(2, 3, 16)
    mask = torch.tensor([[True, True, False], [True, True, False]])
    out = planner.net(x, t, state, text, mask)
    assert out.shape == x.shape
    padded = text.clone()
    padded[:, 2] = 100.0  # only the masked token changes
    assert torch.allclose(planner.net(x, t, state, padded, mask), out, atol=1e-5)
    other = text.clone()
    other[:, 0] += 1.0
    assert not torch.allclose(planner.net(x, t, state, other, mask), out, atol=1e-3)


def test_planner_checkpoint_round_trip_and_damage(tmp_path):
    planner = LatentPlanner(CFG, feature_dim=6, action_dim=2, token_dim=8)
    ckpt = planner_checkpoint(planner, ["a", "b"])
    again, skills = load_planner(ckpt)
    assert skills == ["a", "b"]
    for k, v in planner.state_dict().items():
        assert torch.equal(v, again.state_dict()[k]), k
    del ckpt["skills"]
    with pytest.raises(CheckpointError, match="missing skills"):
        load_planner(ckpt)


def test_language_config_checks():
    with pytest.raises(ValueError, match="execute"):
        LanguageConfig(horizon=2, execute=3)
    with pytest.raises(ValueError, match="multiple of heads"):
        LanguageConfig(model_dim=10, heads=4)


def test_the_plan_free_baseline_sees_features_and_the_instruction():
    from diwa.config import PolicyConfig
    from diwa.language.flat import instruction_act, with_instruction
    from diwa.policy import build_policy

    cond = np.arange(12, dtype=np.float32).reshape(2, 2, 3)  # (N, To, D)
    emb = np.array([[1.0, -1.0], [2.0, -2.0]], np.float32)  # (N, E)
    both = with_instruction(cond, emb)
    assert both.shape == (2, 2, 5) and both[1, 0, 3:].tolist() == [2.0, -2.0] and both[1, 1, :3].tolist() == [9, 10, 11]
    with pytest.raises(ValueError, match="expected cond"):
        with_instruction(cond, emb[:1])
    policy = build_policy(PolicyConfig(hidden=[16], denoising_steps=3, obs_horizon=2, chunk=2, execute=2), 5, 2,
                          seed=0)
    seen = []
    policy.act = lambda c: seen.append(c) or np.zeros((len(c), 2, 2), np.float32)  # record what the policy gets
    out = instruction_act(policy, emb)(cond[:1])
    assert out.shape == (1, 2, 2) and seen[0].shape == (1, 2, 5) and seen[0][0, 0, 3:].tolist() == [1.0, -1.0]


def test_the_instruction_projection_keeps_what_tells_skills_apart_and_drops_the_wording():
    from diwa.language.flat import InstructionProjection, fit_instruction_projection

    rng = np.random.default_rng(0)
    skills, per, dim = 4, 10, 64
    centres = np.zeros((skills, dim))
    centres[np.arange(skills), np.arange(skills)] = 1.0  # skill signal: 4 small directions
    wording = np.r_[np.zeros(skills), np.full(dim - skills, 0.4)]  # per-dim spread: larger in all, elsewhere

    def phrasings(n: int) -> tuple[np.ndarray, np.ndarray]:
        label = np.repeat(np.arange(skills), n)
        return centres[label] + wording * rng.normal(size=(len(label), dim)), label

    train, label = phrasings(per)
    proj = fit_instruction_projection(train, label)
    assert proj.matrix.shape == (dim, skills - 1)
    z = proj(train)
    means = np.stack([z[label == s].mean(0) for s in range(skills)])
    held, held_label = phrasings(5)  # new wordings
    nearest = ((proj(held)[:, None] - means[None]) ** 2).sum(-1).argmin(1)
    assert (nearest == held_label).mean() >= 0.9

    def spread(x: np.ndarray, x_held: np.ndarray) -> float:  # new wordings' distance to their skill's mean / means'
        m = np.stack([x[label == s].mean(0) for s in range(skills)])
        return float(np.linalg.norm(x_held - m[held_label], axis=1).mean() / np.linalg.norm(m - m.mean(0), axis=1).mean())

    assert spread(z, proj(held)) < 0.5 * spread(train, held)
    again = InstructionProjection.from_state(proj.state())
    assert np.allclose(again(held), proj(held), atol=1e-4)
    with pytest.raises(ValueError, match="at least 2 skills"):
        fit_instruction_projection(train[:3], np.zeros(3))


def test_the_report_puts_each_language_model_beside_the_skills_own_policy():
    from stages.report_language import language_lines

    cell = {"success_rate": 0.5, "ci_low": 0.3, "ci_high": 0.7}
    models = {name: {"skills": {"open_drawer": {"train": cell, "heldout": {**cell, "success_rate": 0.25}}},
                     "mean_train": 0.5, "mean_heldout": 0.25} for name in ("planner", "policy")}
    lines = language_lines({"language": {"models": models}, "mean_base": 0.8,
                            "skills": {"open_drawer": {"base": {"success_rate": 0.8}}}})
    assert "LAD planner, training phrasings" in lines[2] and "plan-free policy, held-out phrasings" in lines[2]
    assert lines[4] == "| open_drawer | 80% | 50% [30%, 70%] | 25% [30%, 70%] | 50% [30%, 70%] | 25% [30%, 70%] |"
    assert lines[-1] == "| **mean** | 80% | **50%** | **25%** | **50%** | **25%** |"


class _CountingEnv:
    """A fake env batch: obs are the env's row number, reward 1 where the chunk's first action is positive."""

    def __init__(self, n: int, offset: float) -> None:
        self.num_envs, self.max_episode_steps, self.device, self.offset = n, 8, torch.device("cpu"), offset

    def _obs(self) -> torch.Tensor:
        return (self.offset + torch.arange(self.num_envs, dtype=torch.float32))[:, None, None].expand(-1, 2, 3)

    def reset(self, starts=None):
        self.starts = starts
        return self._obs()

    def step(self, chunk):
        won = chunk[:, 0, 0] > 0
        return DreamStep(obs=self._obs(), final_obs=self._obs(), reward=won.float(), success_prob=won.float(),
                         terminated=won, truncated=torch.zeros_like(won))


def test_instructed_envs_put_each_skills_envs_side_by_side_with_their_instruction():
    a, b = _CountingEnv(2, 0.0), _CountingEnv(3, 10.0)
    env = InstructedEnvs([a, b], [torch.zeros(2, 1), torch.ones(3, 1)])
    assert isinstance(env, ImaginedEnv) and env.num_envs == 5 and env.skill.tolist() == [0, 0, 1, 1, 1]
    obs = env.reset(torch.arange(5))
    assert obs.shape == (5, 2, 4) and a.starts.tolist() == [0, 1] and b.starts.tolist() == [2, 3, 4]
    assert obs[:, 0, 0].tolist() == [0, 1, 10, 11, 12] and obs[:, :, 3].tolist() == [[0, 0]] * 2 + [[1, 1]] * 3
    chunk = torch.tensor([1.0, -1.0, -1.0, 1.0, 1.0])[:, None, None].expand(5, 2, 2)
    out = env.step(chunk)  # each batch got its own rows
    assert out.reward.tolist() == [1, 0, 0, 1, 1] and out.final_obs.shape == (5, 2, 4)
    with pytest.raises(ValueError, match="batch 1"):
        InstructedEnvs([a, b], [torch.zeros(2, 1), torch.ones(2, 1)])


def test_the_planner_reads_tokens_or_its_projected_instruction():
    from stages.evaluate_language import planner_text
    from stages.train_planner import Instructions

    rng = np.random.default_rng(0)
    pooled = rng.normal(size=(6, 5)).astype(np.float32)
    tab = Instructions(torch.randn(6, 3, 5), torch.ones(6, 3, dtype=torch.bool), pooled, [[0, 1, 2], [3, 4, 5]])
    tokens, mask = planner_text(None, tab, [4, 0])
    assert torch.equal(tokens, tab.tokens[[4, 0]]) and mask.shape == (2, 3)
    projection = fit_on_rows(pooled, tab.rows)
    tokens, mask = planner_text(projection, tab, [4, 0])
    assert tokens.shape == (2, 1, 1) and mask.all()  # 2 skills: one LDA direction, one token
    assert np.allclose(tokens[:, 0].numpy(), projection(pooled[[4, 0]]), atol=1e-6)


def test_the_encoder_loads_with_the_network_off_and_embeds_the_same_twice(monkeypatch):
    import socket

    from diwa.language.encoder import embed, load_encoder

    def refuse(*args, **kwargs):
        raise OSError("the test has no network")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    encoder = load_encoder()  # the weights come from the installed package's folder
    texts = ["open the drawer", "could you please turn off the led"]
    first, second = embed(encoder, texts), embed(encoder, texts)
    assert first.pooled.shape == (2, 384) and first.tokens.shape[::2] == (2, 384)
    assert np.allclose(np.linalg.norm(first.pooled, axis=1), 1.0, atol=1e-5)
    assert first.mask.sum(1)[0] < first.mask.sum(1)[1]  # the shorter instruction is padded
    for a, b in ((first.pooled, second.pooled), (first.tokens, second.tokens), (first.mask, second.mask)):
        np.testing.assert_array_equal(a, b)


def test_a_missing_encoder_package_is_a_config_error():
    from diwa.errors import ConfigError
    from diwa.language.encoder import load_encoder

    with pytest.raises(ConfigError, match="'no_such_encoder' cannot be imported.*pip install no-such-encoder"):
        load_encoder("no_such_encoder")


def test_a_users_instruction_is_read_matched_to_a_skill_or_refused():
    from diwa.errors import ConfigError
    from diwa.language.instruct import KnownPhrasings, match_skill, read_instruction

    assert read_instruction("  open   the\tdrawer ") == "open the drawer"
    for empty in ("", "   \n"):
        with pytest.raises(ConfigError, match="the instruction is empty"):
            read_instruction(empty)
    rng = np.random.default_rng(0)
    centre = np.eye(8)[:2] * 3  # two skills' phrasings around two directions, unit vectors
    pooled = np.concatenate([centre[[0] * 5], centre[[1] * 5]]) + rng.normal(0, 0.3, (10, 8))
    pooled /= np.linalg.norm(pooled, axis=1, keepdims=True)
    skill = np.array(["open_drawer"] * 5 + ["turn_on_led"] * 5)
    known = KnownPhrasings(pooled.astype(np.float32), skill, np.array([f"phrasing {i}" for i in range(10)]))
    projection = fit_on_rows(pooled, [list(range(5)), list(range(5, 10))])
    near = pooled[7] + rng.normal(0, 0.05, 8)
    for proj in (None, projection):
        match = match_skill(near / np.linalg.norm(near), known, proj, ["open_drawer", "turn_on_led"])
        assert match.skill == "turn_on_led" and match.closest == "phrasing 7" and match.similarity > 0.9
    with pytest.raises(ConfigError, match="matches none of the planner's skills.*cosine"):
        match_skill(np.eye(8)[5], known, projection, ["open_drawer", "turn_on_led"])  # far from every phrasing
    only = match_skill(pooled[2], known, None, ["open_drawer"])  # a planner of one skill reads only its phrasings
    assert only.skill == "open_drawer"
