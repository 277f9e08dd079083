"""Scripted experts for the PlayTable skills: waypoint state machines over privileged object poses.

Each expert samples one of several strategies per episode (grasp vs hook vs push, contact point,
approach side, speed) and adds Gaussian action noise, so demonstrations are multimodal.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from diwa.envs.playtable import MAX_ROTATION, MAX_TRANSLATION, PlayTableEnv, quat_to_euler

OPEN, CLOSED = 1.0, -1.0
SAFE_Z = 0.25  # ee height that clears every fixture


@dataclass
class Phase:
    """Move the ee to `target` with the gripper at `gripper`; done within `tol` or after `max_steps`."""

    target: np.ndarray
    gripper: float
    tol: float = 0.012
    max_steps: int = 40
    min_steps: int = 0
    contact: bool = False  # moves an object: executed at the expert's (slower) contact speed


Plan = tuple[str, list[Phase], float]  # (strategy name, phases, gripper yaw)


class WaypointExpert:
    """Follows a list of phases with a proportional controller, speed cap and action noise."""

    def __init__(self, phases: list[Phase], yaw: float, speed: float, noise: float, rng: np.random.Generator,
                 contact_speed: float | None = None, strategy: str = "waypoints",
                 tilt: tuple[float, float] = (0.0, 0.0)):
        self.phases, self.yaw, self.speed, self.noise, self.rng = phases, yaw, speed, noise, rng
        self.tilt = tilt  # (roll, pitch) the palm is held at (rad); experts keep it level
        self.strategy = strategy
        self.contact_speed = speed if contact_speed is None else contact_speed
        self.index, self.steps_in_phase = 0, 0

    @property
    def done(self) -> bool:
        """True once every phase has finished."""
        return self.index >= len(self.phases)

    def act(self, env: PlayTableEnv) -> np.ndarray:
        """Next 7-D action in [-1, 1]."""
        ee = env.ee_position()
        while not self.done:
            phase = self.phases[self.index]
            reached = np.linalg.norm(phase.target - ee) < phase.tol and self.steps_in_phase >= phase.min_steps
            if not (reached or self.steps_in_phase >= phase.max_steps):
                break
            self.index, self.steps_in_phase = self.index + 1, 0
        action = np.zeros(7)
        if self.done:
            action[6] = self.phases[-1].gripper
            return action
        phase = self.phases[self.index]
        self.steps_in_phase += 1
        move = (phase.target - ee) / MAX_TRANSLATION
        speed = self.contact_speed if phase.contact else self.speed
        largest = np.abs(move).max()
        if largest > speed:
            move *= speed / largest
        rpy = quat_to_euler(env.data.xquat[env._ids["gripper_body"]])
        turn = np.array([self.tilt[0] - rpy[0], self.tilt[1] - rpy[1], self.yaw - rpy[2]]) / MAX_ROTATION
        action[:3] = move + self.noise * self.rng.standard_normal(3)
        action[3:6] = np.clip(turn, -1, 1) + 0.3 * self.noise * self.rng.standard_normal(3)
        action[6] = phase.gripper
        return np.clip(action, -1.0, 1.0)


def _xyz(x: float, y: float, z: float) -> np.ndarray:
    return np.array([x, y, z], dtype=np.float64)


def _lift(ee: np.ndarray, gripper: float, z: float = SAFE_Z) -> Phase:
    """First phase of every skill: straight up to a safe height when below it."""
    return Phase(_xyz(ee[0], ee[1], max(ee[2], z)), gripper, tol=0.03)


def _open_drawer(env: PlayTableEnv, rng: np.random.Generator) -> Plan:
    h = env.object_positions()["drawer_handle"]  # bar along x, centre h
    ee = env.ee_position()
    ox = rng.uniform(-0.045, 0.045)
    pull_to = h[1] - rng.uniform(0.12, 0.15)
    strategy = "grasp" if rng.random() < 0.5 else "hook"
    if strategy == "grasp":  # grasp the bar from above and pull
        g, y, z = CLOSED, h[1], 0.042
        phases = [_lift(ee, OPEN, 0.18), Phase(_xyz(h[0] + ox, y, 0.13), OPEN, 0.02),
                  Phase(_xyz(h[0] + ox, y, z), OPEN, 0.008), Phase(_xyz(h[0] + ox, y, z), g, 1.0, 4, 4)]
    else:  # hook closed fingers into the gap behind the bar and pull
        g, y, z = CLOSED, h[1] + 0.029, rng.uniform(0.04, 0.05)
        phases = [_lift(ee, CLOSED, 0.18), Phase(_xyz(h[0] + ox, y, 0.15), g, 0.015),
                  Phase(_xyz(h[0] + ox, y, z), g, 0.008)]
    phases += [Phase(_xyz(h[0] + ox, pull_to, z), g, 0.015, 40, contact=True),
               Phase(_xyz(h[0] + ox, pull_to, z), OPEN, 1.0, 3, 3),
               Phase(_xyz(h[0] + ox, pull_to - 0.03, 0.16), OPEN, 0.02)]
    return strategy, phases, 0.0


def _close_drawer(env: PlayTableEnv, rng: np.random.Generator) -> Plan:
    pos = env.object_positions()
    h, front = pos["drawer_handle"], pos["drawer_front"]
    ee = env.ee_position()
    strategy = "push_handle" if rng.random() < 0.5 else "push_panel"
    if strategy == "push_handle":  # push the handle bar
        x, y, z = h[0] + rng.uniform(-0.04, 0.04), h[1] - 0.028, rng.uniform(0.045, 0.06)
    else:  # push the front panel beside the handle
        x = front[0] + rng.choice([-1, 1]) * rng.uniform(0.075, 0.09)
        y, z = front[1] - 0.025, rng.uniform(0.03, 0.06)
    push_to = y + (0.08 - front[1]) + rng.uniform(0.0, 0.02)  # where the push point is when closed
    phases = [_lift(ee, CLOSED, 0.16), Phase(_xyz(x, y - 0.02, 0.14), CLOSED, 0.02),
              Phase(_xyz(x, y, z), CLOSED, 0.01), Phase(_xyz(x, push_to, z), CLOSED, 0.015, 40, contact=True),
              Phase(_xyz(x, y - 0.03, 0.16), CLOSED, 0.02)]
    return strategy, phases, 0.0


def _move_slider(direction: float) -> Callable[[PlayTableEnv, np.random.Generator], Plan]:
    def build(env: PlayTableEnv, rng: np.random.Generator) -> Plan:
        h = env.object_positions()["slider_handle"]  # bar along x at h, 0.08 long
        ee = env.ee_position()
        travel = direction * rng.uniform(0.13, 0.16)
        strategy = "push_end" if rng.random() < 0.5 else "grasp_drag"
        if strategy == "push_end":  # push the end of the bar from the side
            x = h[0] - direction * 0.08
            z = h[2] + rng.uniform(-0.025, -0.005)
            phases = [_lift(ee, CLOSED, 0.2), Phase(_xyz(x, h[1], z + 0.06), CLOSED, 0.01),
                      Phase(_xyz(x, h[1], z), CLOSED, 0.01),
                      Phase(_xyz(x + travel, h[1], z), CLOSED, 0.015, 40, contact=True),
                      Phase(_xyz(x + travel - direction * 0.02, h[1] - 0.05, z + 0.05), CLOSED, 0.02)]
        else:  # grasp the bar from above next to the leading post and drag it
            x = h[0] + direction * rng.uniform(0.016, 0.024)
            z = h[2] - 0.013
            phases = [_lift(ee, OPEN, 0.2), Phase(_xyz(x, h[1], z + 0.08), OPEN, 0.02),
                      Phase(_xyz(x, h[1], z), OPEN, 0.008), Phase(_xyz(x, h[1], z), CLOSED, 1.0, 4, 4),
                      Phase(_xyz(x + travel, h[1], z), CLOSED, 0.015, 40, contact=True),
                      Phase(_xyz(x + travel, h[1], z), OPEN, 1.0, 3, 3),
                      Phase(_xyz(x + travel, h[1] - 0.04, z + 0.07), OPEN, 0.02)]
        return strategy, phases, 0.0

    return build


def _switch(direction: float) -> Callable[[PlayTableEnv, np.random.Generator], Plan]:
    def build(env: PlayTableEnv, rng: np.random.Generator) -> Plan:
        k = env.object_positions()["switch_knob"]  # box, half y 0.01, sliding along y
        ee = env.ee_position()
        travel = direction * rng.uniform(0.06, 0.075)
        x = k[0] + rng.uniform(-0.008, 0.008)
        strategy = "push_face" if rng.random() < 0.5 else "grasp_across"
        if strategy == "push_face":  # push the knob's face with closed fingertips
            y, z, yaw, g = k[1] - direction * 0.036, rng.uniform(0.155, 0.17), 0.0, CLOSED
            phases = [_lift(ee, g), Phase(_xyz(x, y, 0.24), g, 0.02), Phase(_xyz(x, y, z), g, 0.01)]
        else:  # grasp the knob from above with the fingers turned across it
            y, z, yaw, g = k[1], 0.165, np.pi / 2, CLOSED
            phases = [_lift(ee, OPEN), Phase(_xyz(x, y, 0.25), OPEN, 0.02, 40, 10),
                      Phase(_xyz(x, y, z), OPEN, 0.008), Phase(_xyz(x, y, z), g, 1.0, 4, 4)]
        phases += [Phase(_xyz(x, y + travel, z), g, 0.012, 30, contact=True),
                   Phase(_xyz(x, y + travel, z), OPEN, 1.0, 2, 2),
                   Phase(_xyz(x, y + travel - direction * 0.02, 0.25), OPEN, 0.02)]
        return strategy, phases, yaw

    return build


def _press_button(env: PlayTableEnv, rng: np.random.Generator) -> Plan:
    b = env.object_positions()["button_cap"]
    ee = env.ee_position()
    x, y = b[0] + rng.uniform(-0.006, 0.006), b[1] + rng.uniform(-0.005, 0.005)
    strategy = "from_above" if rng.random() < 0.5 else "from_side"
    if strategy == "from_above":  # straight down from above
        approach = [Phase(_xyz(x, y, 0.12), CLOSED, 0.015)]
    else:  # come in low from one side, then press
        side = rng.uniform(-np.pi, np.pi)
        approach = [Phase(_xyz(x + 0.08 * np.cos(side), y + 0.08 * np.sin(side), 0.07), CLOSED, 0.02),
                    Phase(_xyz(x, y, 0.06), CLOSED, 0.01)]
    press = [Phase(_xyz(x, y, 0.016), CLOSED, 0.009, 12, contact=True),  # down to the stop
             Phase(_xyz(x, y, 0.055), CLOSED, 0.01, contact=True),  # let the button follow the finger up
             Phase(_xyz(x, y, 0.12), CLOSED, 0.02)]
    phases = [_lift(ee, CLOSED, 0.12)] + approach + press
    return strategy, phases, rng.uniform(-0.4, 0.4)


STRATEGY_BUILDERS: dict[str, Callable[[PlayTableEnv, np.random.Generator], Plan]] = {
    "open_drawer": _open_drawer,
    "close_drawer": _close_drawer,
    "move_slider_left": _move_slider(-1.0),
    "move_slider_right": _move_slider(1.0),
    "turn_on_lightbulb": _switch(1.0),
    "turn_off_lightbulb": _switch(-1.0),
    "turn_on_led": _press_button,
    "turn_off_led": _press_button,
}


def make_expert(skill: str, env: PlayTableEnv, rng: np.random.Generator, noise: float = 0.1,
                contact_speed: tuple[float, float] = (0.5, 1.0),
                speed_range: tuple[float, float] = (0.6, 1.0)) -> WaypointExpert:
    """A scripted expert for `skill` from the env's current state, with a freshly sampled strategy."""
    strategy, phases, yaw = STRATEGY_BUILDERS[skill](env, rng)
    speed = rng.uniform(*speed_range)
    return WaypointExpert(phases, yaw=yaw, speed=speed, noise=noise, rng=rng,
                          contact_speed=min(speed, rng.uniform(*contact_speed)), strategy=strategy)
