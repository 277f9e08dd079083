"""Natural-language instructions per skill: phrasings for training and held-out ones for evaluation.

An env gives its own as `EnvSpec.instructions` (skill -> {"train": ..., "heldout": ...}); the tables here are
PlayTable's (its spec's `instructions` is `PLAYTABLE`). The held-out phrasings are written differently from the training ones (synonyms, word order,
politeness, indirect requests), so a policy that only memorised strings fails on them.
"""
from __future__ import annotations

from typing import Literal, Mapping, Sequence

Split = Literal["train", "heldout"]
Table = Mapping[str, Mapping[str, Sequence[str]]]  # skill -> split -> phrasings

TRAIN: dict[str, tuple[str, ...]] = {
    "open_drawer": (
        "open the drawer", "pull the drawer open", "open the drawer of the table", "pull out the drawer",
        "slide the drawer out", "drawer: open it", "grasp the drawer handle and pull", "open up the drawer",
        "pull the handle of the drawer", "make the drawer open",
    ),
    "close_drawer": (
        "close the drawer", "push the drawer closed", "shut the drawer", "push the drawer in",
        "slide the drawer back in", "drawer: close it", "push the drawer handle forward", "close up the drawer",
        "push the drawer shut", "make the drawer closed",
    ),
    "move_slider_left": (
        "move the slider to the left", "slide the door to the left", "push the sliding door left",
        "move the sliding door to the left side", "slide the slider left", "shift the slider leftwards",
        "push the slider to the left", "move the door of the cabinet left", "slider: move it left",
        "slide the cabinet door to the left",
    ),
    "move_slider_right": (
        "move the slider to the right", "slide the door to the right", "push the sliding door right",
        "move the sliding door to the right side", "slide the slider right", "shift the slider rightwards",
        "push the slider to the right", "move the door of the cabinet right", "slider: move it right",
        "slide the cabinet door to the right",
    ),
    "turn_on_lightbulb": (
        "turn on the lightbulb", "switch the light bulb on", "flip the switch to turn on the bulb",
        "light up the bulb", "push the switch up to light the lamp", "turn the lamp on", "switch on the bulb",
        "make the lightbulb glow", "lightbulb: turn it on", "move the switch to light the bulb",
    ),
    "turn_off_lightbulb": (
        "turn off the lightbulb", "switch the light bulb off", "flip the switch to turn off the bulb",
        "put out the bulb", "push the switch down to darken the lamp", "turn the lamp off", "switch off the bulb",
        "make the lightbulb go dark", "lightbulb: turn it off", "move the switch to darken the bulb",
    ),
    "turn_on_led": (
        "turn on the led", "press the button to turn the led on", "switch the led on", "light up the led",
        "push the button so the led lights", "turn the green light on", "press the button and light the led",
        "make the led glow", "led: turn it on", "switch on the small light",
    ),
    "turn_off_led": (
        "turn off the led", "press the button to turn the led off", "switch the led off", "put out the led",
        "push the button so the led goes dark", "turn the green light off", "press the button and darken the led",
        "make the led go dark", "led: turn it off", "switch off the small light",
    ),
}

HELDOUT: dict[str, tuple[str, ...]] = {
    "open_drawer": (
        "could you please open the drawer", "the drawer should be open", "yank the drawer towards you",
        "drawer open, please", "I need the drawer pulled out",
    ),
    "close_drawer": (
        "could you please close the drawer", "the drawer should be closed", "shove the drawer back",
        "drawer closed, please", "I need the drawer pushed in",
    ),
    "move_slider_left": (
        "could you please move the sliding panel leftward", "the slider should be on the left",
        "nudge the sliding door over to the left", "slider left, please", "I need the cabinet door slid left",
    ),
    "move_slider_right": (
        "could you please move the sliding panel rightward", "the slider should be on the right",
        "nudge the sliding door over to the right", "slider right, please", "I need the cabinet door slid right",
    ),
    "turn_on_lightbulb": (
        "could you please switch the lamp on", "the bulb should be lit", "toggle the switch so the bulb shines",
        "bulb on, please", "I need some light from the bulb",
    ),
    "turn_off_lightbulb": (
        "could you please switch the lamp off", "the bulb should be dark", "toggle the switch so the bulb stops shining",
        "bulb off, please", "I need the bulb to stop glowing",
    ),
    "turn_on_led": (
        "could you please switch the led on", "the led should be lit", "hit the button so the diode shines",
        "led on, please", "I need the little green lamp lit",
    ),
    "turn_off_led": (
        "could you please switch the led off", "the led should be dark", "hit the button so the diode stops shining",
        "led off, please", "I need the little green lamp off",
    ),
}


PLAYTABLE: dict[str, dict[str, tuple[str, ...]]] = {s: {"train": TRAIN[s], "heldout": HELDOUT[s]} for s in TRAIN}


def instructions(skill: str, split: Split = "train", table: Table | None = None) -> tuple[str, ...]:
    """The phrasings of one skill in one split of `table` (None: PlayTable's); a clear error for an unknown skill
    or split."""
    if split not in ("train", "heldout"):
        raise ValueError(f"unknown instruction split {split!r} (allowed: train, heldout)")
    table = PLAYTABLE if table is None else table
    if skill not in table or not table[skill].get(split):
        raise KeyError(f"no instructions for skill {skill!r} in split {split} (skills with instructions: "
                       f"{', '.join(sorted(table)) or 'none'}; an env gives them as EnvSpec.instructions)")
    return tuple(table[skill][split])


def all_instructions(skills: list[str] | tuple[str, ...], split: Split = "train",
                     table: Table | None = None) -> list[tuple[str, str]]:
    """(skill, phrasing) pairs of the given skills in one split of `table` (None: PlayTable's), in a fixed order."""
    return [(skill, text) for skill in skills for text in instructions(skill, split, table)]
