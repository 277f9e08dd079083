"""CALVIN-style instruction chains: feasible skill sequences from a reset scene, rolled out one after another.

A chain starts from a random reset scene (no skill precondition forced) and draws `length` skills in a
row, each feasible in the scene the previous successes would leave. The scene is predicted
symbolically as an interval per variable: a success of moved(var, sign, thr) moves var by at least
thr (so anywhere from there to the joint's end), switched(var, to) sets var. A skill is feasible only
when it is feasible for every value in the interval, so every drawn chain can be completed whatever
the previous subtasks did within their oracles. The rollout runs subtask k of every live chain at
once, each env restarted from its own state with its own subtask's oracle; a chain ends at its
first failure. The metric is CALVIN's average successful length and the share of chains that
complete at least k subtasks, k = 1..length.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from diwa.envs.layout import SCENE_DIM, SCENE_INDEX
from diwa.envs.skills import DRAWER_DELTA, SLIDER_DELTA
from diwa.evaluation.rollout import ActFn, replan_episodes
from diwa.evaluation.stats import wilson_interval
from diwa.world_model.featurizer import Featurizer

JOINT_RANGES: dict[str, tuple[float, float]] = {"drawer": (0.0, 0.16), "slider": (-0.12, 0.12)}  # playtable.xml
MARGIN = 0.005  # room a move needs beyond its threshold before the joint's stop (m): a stop is soft
Belief = dict[str, tuple[float, float]]  # scene variable -> the interval it is predicted to lie in
BindFn = Callable[[Sequence[int], int], ActFn]  # (chain indices, position) -> ActFn for those chains' envs, in order


@dataclass(frozen=True)
class Moved:
    """The effect of a moved(variable, sign, threshold) oracle."""

    variable: str
    sign: float
    threshold: float


@dataclass(frozen=True)
class Switched:
    """The effect of a switched(variable, to) oracle."""

    variable: str
    to: float


Effect = Moved | Switched

# The symbolic effect of each PlayTable skill's success (mirrors diwa.envs.skills.SKILLS; a test checks the oracles).
EFFECTS: dict[str, Effect] = {
    "open_drawer": Moved("drawer", +1, DRAWER_DELTA),
    "close_drawer": Moved("drawer", -1, DRAWER_DELTA),
    "move_slider_left": Moved("slider", -1, SLIDER_DELTA),
    "move_slider_right": Moved("slider", +1, SLIDER_DELTA),
    "turn_on_lightbulb": Switched("bulb", 1.0),
    "turn_off_lightbulb": Switched("bulb", 0.0),
    "turn_on_led": Switched("led", 1.0),
    "turn_off_led": Switched("led", 0.0),
}


def scene_belief(scene: np.ndarray) -> Belief:
    """The exact belief of an observed scene (SCENE_DIM,): every variable's interval is its value."""
    scene = np.asarray(scene, dtype=float)  # (SCENE_DIM,)
    if scene.shape != (SCENE_DIM,):
        raise ValueError(f"a scene is ({SCENE_DIM},), got {scene.shape}")
    return {name: (float(scene[i]), float(scene[i])) for name, i in SCENE_INDEX.items()}


def _effect(skill: str) -> Effect:
    if skill not in EFFECTS:
        raise KeyError(f"no chain effect for skill {skill!r} (known: {', '.join(EFFECTS)})")
    return EFFECTS[skill]


def feasible(skill: str, belief: Belief, margin: float = MARGIN) -> bool:
    """Whether `skill` can succeed from every scene in `belief`: room to move, or not already switched."""
    effect = _effect(skill)
    lo, hi = belief[effect.variable]
    if isinstance(effect, Moved):
        low, high = JOINT_RANGES[effect.variable]
        if effect.sign > 0:
            return hi + effect.threshold <= high - margin
        return lo - effect.threshold >= low + margin
    return abs(lo - (1 - effect.to)) < 0.5 and abs(hi - (1 - effect.to)) < 0.5


def predict(skill: str, belief: Belief) -> Belief:
    """The belief after a success of `skill`: a move by at least its threshold, or the switch set."""
    effect = _effect(skill)
    lo, hi = belief[effect.variable]
    if isinstance(effect, Moved):
        low, high = JOINT_RANGES[effect.variable]
        after = (min(lo + effect.threshold, high), high) if effect.sign > 0 else (low, max(hi - effect.threshold, low))
    else:
        after = (effect.to, effect.to)
    return {**belief, effect.variable: after}


def _completable(belief: Belief, previous: str | None, remaining: int, skills: Sequence[str]) -> bool:
    if remaining == 0:
        return True
    return any(s != previous and feasible(s, belief) and _completable(predict(s, belief), s, remaining - 1, skills)
               for s in skills)


def sample_chain(scene: np.ndarray, skills: Sequence[str], length: int, rng: np.random.Generator) -> list[str]:
    """`length` skills in a row from `scene` (SCENE_DIM,), each feasible after the previous ones, none twice in a row
    (each drawn uniformly among those the rest of a chain can follow); a ValueError when the scene admits none."""
    belief, chain = scene_belief(scene), []
    for left in range(length, 0, -1):
        previous = chain[-1] if chain else None
        options = [s for s in skills if s != previous and feasible(s, belief)
                   and _completable(predict(s, belief), s, left - 1, skills)]
        if not options:
            raise ValueError(f"no chain of {length} among {list(skills)} from this scene")
        chain.append(options[int(rng.integers(len(options)))])
        belief = predict(chain[-1], belief)
    return chain


@dataclass(frozen=True)
class Chain:
    """One chain: its seed, the reset state it starts from, and its skills in order."""

    seed: int
    state: np.ndarray = field(repr=False)  # the env's full simulator state after reset(seed)
    skills: list[str]


def sample_chains(env: Any, first_seed: int, count: int, skills: Sequence[str], length: int,
                  max_tries: int = 100) -> list[Chain]:
    """`count` chains from seeds first_seed, first_seed + 1, ...: env.reset(seed) with no skill gives the scene,
    default_rng(seed) draws the skills; a scene admitting no chain (a small skill set) is skipped, and a ValueError
    is raised after max_tries * count seeds."""
    chains: list[Chain] = []
    for seed in range(first_seed, first_seed + max_tries * count):
        if len(chains) == count:
            break
        env.reset(seed=seed, options={"skill": None})
        scene = env.unwrapped.scene_state()  # (SCENE_DIM,)
        try:
            drawn = sample_chain(scene, skills, length, np.random.default_rng(seed))
        except ValueError:
            continue
        chains.append(Chain(seed, env.unwrapped.get_state(), drawn))
    if len(chains) < count:
        raise ValueError(f"only {len(chains)} of {count} scenes from seed {first_seed} admit a chain of {length} "
                         f"among {list(skills)}")
    return chains


def rollout_chains(envs: Sequence[Any], bind: BindFn, featurizer: Featurizer, chains: Sequence[Chain], *,
                   max_steps: int, execute: int, obs_horizon: int = 1) -> list[int]:
    """Each chain's successful length (0..its length), len(envs) chains at a time, a chain ending at its first
    failure; `bind(chain indices, k)` is called after the live envs were reset for subtask k."""
    if not envs:
        raise ValueError("rollout_chains needs at least one env")
    lengths = [0] * len(chains)
    for lo in range(0, len(chains), len(envs)):
        group = list(range(lo, min(lo + len(envs), len(chains))))
        states = {c: chains[c].state for c in group}
        alive = list(group)
        for k in range(max(len(chains[c].skills) for c in group)):
            alive = [c for c in alive if k < len(chains[c].skills)]
            if not alive:
                break
            live_envs = [envs[c - lo] for c in alive]
            obs = [env.reset(options={"state": states[c], "skill": chains[c].skills[k]})[0]
                   for env, c in zip(live_envs, alive)]
            success, *_ = replan_episodes(live_envs, obs, bind(alive, k), featurizer, max_steps=max_steps,
                                          execute=execute, obs_horizon=obs_horizon)  # a new episode per subtask
            for env, c, won in zip(live_envs, alive, success):
                if won:
                    lengths[c] += 1
                    states[c] = env.unwrapped.get_state()
            alive = [c for c, won in zip(alive, success) if won]
    return lengths


def chain_summary(lengths: Sequence[int], length: int) -> dict[str, Any]:
    """CALVIN's average successful length and, per position k = 1..length, the share of chains completing at least
    k subtasks with its 95% Wilson interval."""
    counts = np.asarray(lengths, dtype=int)  # (N,)
    if not len(counts) or counts.min() < 0 or counts.max() > length:
        raise ValueError(f"chain lengths must be in [0, {length}] and not empty, got {list(lengths)}")
    positions = []
    for k in range(1, length + 1):
        won = int((counts >= k).sum())
        low, high = wilson_interval(won, len(counts))
        positions.append({"position": k, "success_rate": won / len(counts), "ci_low": low, "ci_high": high,
                          "successes": won})
    return {"average_length": float(counts.mean()), "chains": len(counts), "length": length,
            "positions": positions, "lengths": counts.tolist()}
