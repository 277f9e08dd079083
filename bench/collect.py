"""Benchmark: PlayTable env steps per second with and without rendering, and env overhead vs physics.

    python -m bench.collect [--steps N]

Prints measured rates and the ratio of a full env step to the raw physics steps it contains
(mj_step x frame_skip from the same states). Not a test: numbers depend on the machine.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from diwa.envs.rendering import select_backend


def _rate(env, agent_rng: np.random.Generator, steps: int) -> tuple[float, list[np.ndarray]]:
    env.reset(seed=0)
    states = []
    start = time.perf_counter()
    for _ in range(steps):
        states.append(env.get_state())
        env.step(agent_rng.uniform(-1, 1, 7))
    return steps / (time.perf_counter() - start), states


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="env steps per measurement")
    args = parser.parse_args()
    select_backend("auto")
    import mujoco

    from diwa.envs.playtable import PlayTableEnv

    vector = PlayTableEnv(obs_keys=["proprio", "scene", "blocks"])
    vec_rate, states = _rate(vector, np.random.default_rng(0), args.steps)
    # Raw physics: the same frame_skip physics steps from the same recorded states.
    start = time.perf_counter()
    for state in states:
        mujoco.mj_setState(vector.model, vector.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_step(vector.model, vector.data, nstep=vector.frame_skip)
    physics = time.perf_counter() - start
    set_state = time.perf_counter()
    for state in states:
        mujoco.mj_setState(vector.model, vector.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    physics -= time.perf_counter() - set_state  # remove the cost of restoring states
    physics_rate = len(states) / physics
    image = PlayTableEnv(obs_keys=["proprio", "scene", "blocks", "rgb_static", "rgb_gripper"])
    img_rate, _ = _rate(image, np.random.default_rng(0), max(args.steps // 10, 50))
    image.close()
    print(f"frame_skip {vector.frame_skip} (physics dt {vector.model.opt.timestep} s)")
    print(f"env steps/s, vector obs (proprio, scene, blocks): {vec_rate:9.1f}")
    print(f"env steps/s, + two 64x64 RGB cameras ({__import__('os').environ.get('MUJOCO_GL')}): {img_rate:9.1f}")
    print(f"raw physics (mj_step x {vector.frame_skip}) per env step/s:      {physics_rate:9.1f}")
    ratio = physics_rate / vec_rate
    print(f"full env step / raw physics time: {ratio:.2f}x  (env overhead {ratio - 1:.2f}x physics; aim <= 3x)")
    print(f"rendering slowdown: {vec_rate / img_rate:.1f}x")


if __name__ == "__main__":
    main()
