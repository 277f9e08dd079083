"""`diwa check-env`: check a built environment against its EnvSpec and the contract (diwa.envs.contract).

Each check gives one `CheckResult` (PASS, FAIL or SKIP with a detail): the env builds and implements the
contract, observations have the declared keys and shapes, `set_state(get_state())` replays bit-exactly,
seeding is deterministic, `info["success"]` agrees with the skill's oracle on expert and random episodes, and
each scripted expert succeeds often enough. A check that raises fails with the exception as its detail.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import gymnasium as gym
import numpy as np

from diwa.envs.contract import CameraEnv, DiwaEnv, oracle_keys, oracle_view
from diwa.envs.registry import EnvSpec

PASS, FAIL, SKIP = "PASS", "FAIL", "SKIP"


@dataclass(frozen=True)
class CheckResult:
    """The outcome of one check: its name, PASS / FAIL / SKIP, and what was seen."""

    name: str
    status: str
    detail: str

    @property
    def ok(self) -> bool:
        """True unless the check failed (a skipped check is no failure)."""
        return self.status != FAIL

    def line(self) -> str:
        """One line: 'PASS name: detail'."""
        return f"{self.status} {self.name}: {self.detail}"


@dataclass
class CheckSettings:
    """How hard to check: episodes per skill and kind, their step limit, the expert's bar, seeds and noise."""

    skills: Sequence[str] | None = None  # None: every skill of the spec
    episodes: int = 5  # expert episodes and random episodes per skill
    max_steps: int = 72
    expert_threshold: float = 0.8  # the least success rate of each scripted expert
    replay_steps: int = 20  # steps replayed after set_state(get_state())
    seed: int = 0
    noise: float = 0.0  # expert action noise
    image_size: int = 64
    render: bool = False  # also render every declared camera and image key (needs an OpenGL backend)
    options: Mapping[str, Any] = field(default_factory=dict)  # params env.options, handed to make_env


class _Failed(Exception):
    """A check's failure with its detail."""


def _vector_keys(spec: EnvSpec) -> list[str]:
    return list(spec.obs_shapes)


def _random_action(space: gym.Space, rng: np.random.Generator) -> np.ndarray:
    """A uniform action in a Box (standard normal along unbounded dims)."""
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    bounded = np.isfinite(low) & np.isfinite(high)
    a = np.where(bounded, rng.uniform(np.where(bounded, low, 0), np.where(bounded, high, 1)),
                 rng.standard_normal(low.shape))
    return a.astype(space.dtype)


def _shape_problems(spec: EnvSpec, obs: Mapping[str, Any], keys: Sequence[str], image_size: int) -> list[str]:
    """What is wrong with one observation dict: missing or extra keys, shapes, dtypes, non-finite values."""
    problems = []
    if set(obs) != set(keys):
        problems.append(f"keys {sorted(obs)}, asked for {sorted(keys)}")
    for key in keys:
        if key not in obs:
            continue
        value = np.asarray(obs[key])
        if key in spec.obs_shapes:
            want, dtype = spec.obs_shapes[key], np.float32
        else:
            want, dtype = (image_size, image_size, 3), np.uint8
        if value.shape != tuple(want):
            problems.append(f"{key} has shape {value.shape}, the spec declares {tuple(want)}")
        elif value.dtype != dtype:
            problems.append(f"{key} is {value.dtype}, expected {np.dtype(dtype)}")
        elif key in spec.obs_shapes and not np.isfinite(value).all():
            problems.append(f"{key} holds non-finite values")
    return problems


def _same(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray]) -> str | None:
    """None when two observation dicts are bit-identical, else the first key that differs and by how much."""
    for key in a:
        x, y = np.asarray(a[key]), np.asarray(b.get(key))
        if x.shape != y.shape or not np.array_equal(x, y):
            gap = float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))) if x.shape == y.shape else None
            return f"{key!r} differs" + (f" by up to {gap:.3g}" if gap is not None else f" in shape {x.shape} vs {y.shape}")
    return None


def _check(name: str, fn: Callable[[], str]) -> CheckResult:
    """Run one check: PASS with its detail, FAIL with the _Failed detail or the exception it raised."""
    try:
        return CheckResult(name, PASS, fn())
    except _Failed as err:
        return CheckResult(name, FAIL, str(err))
    except Exception as err:  # noqa: BLE001  a broken env may raise anything: one FAIL line, not a traceback
        return CheckResult(name, FAIL, f"raised {type(err).__name__}: {err}")


def check_env(spec: EnvSpec, settings: CheckSettings | None = None) -> list[CheckResult]:
    """Build `spec`'s env and run every check on it; one CheckResult per check, in a fixed order."""
    s = settings or CheckSettings()
    skills = list(s.skills) if s.skills is not None else list(spec.skills)
    unknown = [k for k in skills if k not in spec.skills]
    if unknown:
        return [CheckResult("skills", FAIL, f"{', '.join(unknown)} not skills of env {spec.name!r} "
                                            f"(its skills: {', '.join(spec.skills)})")]
    keys = _vector_keys(spec) + (list(spec.images) if s.render else [])
    holder: dict[str, Any] = {}

    def build() -> str:
        env = spec.make_env(obs_keys=keys, image_size=s.image_size, **dict(s.options))
        holder["env"] = env
        missing = [m for m in ("reset", "step", "get_state", "set_state") if not callable(getattr(env.unwrapped, m, None))]
        if missing or not isinstance(env.unwrapped, DiwaEnv):
            raise _Failed(f"{type(env.unwrapped).__name__} lacks {', '.join(missing) or 'observation_space/action_space'}"
                          " (diwa.envs.contract.DiwaEnv)")
        if spec.cameras and not isinstance(env.unwrapped, CameraEnv):
            raise _Failed(f"the spec declares cameras {', '.join(spec.cameras)} but the env has no render_camera")
        options = f", options {dict(s.options)}" if s.options else ""
        return f"{type(env.unwrapped).__name__} with {', '.join(keys)}{options}"

    results = [_check("build", build)]
    if not results[0].ok:
        return results
    env = holder["env"]
    results.append(_check("observations", lambda: _observations(spec, env, keys, skills, s)))
    results.append(_check("state round-trip", lambda: _round_trip(env, skills[0], s)))
    results.append(_check("seeding", lambda: _seeding(env, skills[0], s)))
    episodes: dict[str, list[tuple[bool, int]]] = {}
    results.append(_check("oracle agreement", lambda: _oracle_agreement(spec, env, skills, s, episodes)))
    results.append(_check("experts", lambda: _experts(episodes, s)) if episodes else
                   CheckResult("experts", FAIL, "no expert episode ran (see oracle agreement)"))
    if s.render:
        results.append(_check("cameras", lambda: _cameras(spec, env, skills[0], s)))
    else:
        results.append(CheckResult("cameras", SKIP, f"{', '.join(spec.cameras)} not rendered (--render renders each)"
                                   if spec.cameras else "the spec declares none"))
    env.close()
    return results


def _observations(spec: EnvSpec, env: gym.Env, keys: Sequence[str], skills: Sequence[str], s: CheckSettings) -> str:
    """Reset without a skill and with each skill, then step: every observation has the declared keys and shapes."""
    space = env.observation_space
    declared = {k: tuple(space[k].shape) for k in keys if isinstance(space, gym.spaces.Dict) and k in space.spaces}
    for key in spec.obs_shapes:
        if key in keys and declared.get(key) != tuple(spec.obs_shapes[key]):
            raise _Failed(f"observation_space[{key!r}] is {declared.get(key)}, the spec declares "
                          f"{tuple(spec.obs_shapes[key])}")
    rng = np.random.default_rng(s.seed)
    for skill in [None, *skills]:
        options = {"skill": skill} if skill else None
        obs, info = env.reset(seed=s.seed, options=options)
        where = f"reset({'skill=' + skill if skill else 'no skill'})"
        problems = _shape_problems(spec, obs, keys, s.image_size)
        if skill and "success" not in info:
            problems.append("no info['success'] with a skill set")
        obs, _, _, _, info = env.step(_random_action(env.action_space, rng))
        problems += [f"{p} after a step" for p in _shape_problems(spec, obs, keys, s.image_size)]
        if skill and "success" not in info:
            problems.append("no info['success'] after a step with a skill set")
        if problems:
            raise _Failed(f"{where}: {'; '.join(problems)}")
    shapes = ", ".join(f"{k} {tuple(spec.obs_shapes[k]) if k in spec.obs_shapes else 'image'}" for k in keys)
    return f"{shapes} after reset without a skill, with each of {len(skills)} skill(s), and a step"


def _run(env: gym.Env, actions: Sequence[np.ndarray]) -> list[tuple[dict, float, Any]]:
    """Step `actions`; (obs, reward, info['success']) per step."""
    out = []
    for a in actions:
        obs, reward, _, _, info = env.step(a)
        out.append(({k: np.array(v) for k, v in obs.items()}, float(reward), info.get("success")))
    return out


def _round_trip(env: gym.Env, skill: str, s: CheckSettings) -> str:
    """Mid-episode get_state, N steps, set_state, the same N steps: bit-identical observations, rewards, success."""
    rng = np.random.default_rng(s.seed + 1)
    env.reset(seed=s.seed, options={"skill": skill})
    at_reset = np.shape(env.unwrapped.get_state())
    _run(env, [_random_action(env.action_space, rng) for _ in range(5)])
    state = np.array(env.unwrapped.get_state(), copy=True)
    if state.shape != at_reset:  # the recorders stack one state per frame (data/*.hdf5 `states`)
        raise _Failed(f"get_state() is {at_reset} after reset but {state.shape} after 5 steps: its size must not change")
    actions = [_random_action(env.action_space, rng) for _ in range(s.replay_steps)]
    first = _run(env, actions)
    env.unwrapped.set_state(state)
    again = np.asarray(env.unwrapped.get_state())
    if again.shape != state.shape or not np.array_equal(again, state):
        raise _Failed("get_state() right after set_state(s) is not s")
    second = _run(env, actions)
    for t, ((o1, r1, s1), (o2, r2, s2)) in enumerate(zip(first, second)):
        diff = _same(o1, o2)
        if diff is None and (r1 != r2 or s1 != s2):
            diff = f"reward {r1} vs {r2}, success {s1} vs {s2}"
        if diff is not None:
            raise _Failed(f"set_state(get_state()) then {s.replay_steps} steps: step {t + 1} of the replay: {diff}")
    return f"set_state(get_state()) mid-episode, then {s.replay_steps} steps replay bit-exactly ({state.size} state dims)"


def _seeding(env: gym.Env, skill: str, s: CheckSettings) -> str:
    """Same seed, same start (with and without a skill); different seeds, different starts."""
    for options in (None, {"skill": skill}):
        what = f"with skill {skill}" if options else "without a skill"
        a, _ = env.reset(seed=s.seed, options=options)
        a = {k: np.array(v) for k, v in a.items()}
        b, _ = env.reset(seed=s.seed, options=options)
        diff = _same(a, b)
        if diff is not None:
            raise _Failed(f"reset(seed={s.seed}) twice {what}: {diff}")
        c, _ = env.reset(seed=s.seed + 1, options=options)
        if _same(a, c) is None:
            raise _Failed(f"reset(seed={s.seed}) and reset(seed={s.seed + 1}) {what} give the same start")
    return f"reset(seed={s.seed}) twice identical, seed {s.seed + 1} differs, with and without a skill"


def _oracle_agreement(spec: EnvSpec, env: gym.Env, skills: Sequence[str], s: CheckSettings,
                      episodes: dict[str, list[tuple[bool, int]]]) -> str:
    """info['success'] against the skill's oracle on oracle_view(first obs, obs), on expert and random episodes."""
    keys = oracle_keys(spec)
    steps, problems = 0, []
    for skill in skills:
        oracle = spec.skills[skill].success
        episodes[skill] = []
        for kind in ("expert", "random"):
            for i in range(s.episodes):
                reset_seed = s.seed + 1000 * (kind == "random") + i
                rng = np.random.default_rng([s.seed, i, kind == "random"])
                obs, info = env.reset(seed=reset_seed, options={"skill": skill})
                start = np.array(oracle_view(obs, keys), dtype=np.float64)
                agent = spec.make_expert(skill, env, rng, s.noise) if kind == "expert" else None
                succeeded = False
                for t in range(s.max_steps + 1):
                    said, judged = bool(info.get("success", False)), bool(oracle(start, np.array(oracle_view(
                        obs, keys), dtype=np.float64)))
                    steps += 1
                    if said != judged and len(problems) < 3:
                        problems.append(f"{skill} {kind} episode {i} step {t}: info['success'] {said}, oracle {judged}")
                    if said or judged or t == s.max_steps:
                        succeeded = said
                        break
                    action = agent.act(env) if agent is not None else _random_action(env.action_space, rng)
                    obs, _, terminated, truncated, info = env.step(action)
                    if (terminated or truncated) and not info.get("success", False):
                        break
                if kind == "expert":
                    episodes[skill].append((succeeded, t))
    if problems:
        raise _Failed("; ".join(problems))
    return (f"{steps} steps of {s.episodes} expert + {s.episodes} random episodes per skill "
            f"({', '.join(skills)}) on {', '.join(keys)}: info['success'] == oracle")


def _experts(episodes: Mapping[str, list[tuple[bool, int]]], s: CheckSettings) -> str:
    """Each scripted expert's success rate on its episodes is at least the threshold."""
    rates = {skill: sum(ok for ok, _ in eps) / len(eps) for skill, eps in episodes.items() if eps}
    shown = ", ".join(f"{skill} {sum(ok for ok, _ in episodes[skill])}/{len(episodes[skill])}" for skill in rates)
    low = [skill for skill, rate in rates.items() if rate < s.expert_threshold]
    if low:
        raise _Failed(f"{shown}: {', '.join(low)} below {s.expert_threshold:.2f}")
    return f"{shown} (each >= {s.expert_threshold:.2f}, noise {s.noise})"


def _cameras(spec: EnvSpec, env: gym.Env, skill: str, s: CheckSettings) -> str:
    """Every declared camera renders an (image_size, image_size, 3) uint8 frame."""
    env.reset(seed=s.seed, options={"skill": skill})
    want = (s.image_size, s.image_size, 3)
    for camera in spec.cameras:
        frame = np.asarray(env.unwrapped.render_camera(camera))
        if frame.shape != want or frame.dtype != np.uint8:
            raise _Failed(f"render_camera({camera!r}) gave {frame.shape} {frame.dtype}, expected {want} uint8")
    return f"{', '.join(spec.cameras) or 'none declared'} render {want} uint8"
