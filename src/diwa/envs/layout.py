"""PlayTable's state vectors, which entry is which: shared by the env and the skills' oracles (no MuJoCo import)."""
from __future__ import annotations

BLOCKS = ("block_red", "block_blue", "block_pink")
JOINTS = ("drawer", "slider", "button", "switch")
# scene = [drawer, slider, button, switch, led, bulb]; blocks = per block [x, y, z, qw, qx, qy, qz]
SCENE_INDEX = {"drawer": 0, "slider": 1, "button": 2, "switch": 3, "led": 4, "bulb": 5}
SCENE_DIM = len(SCENE_INDEX)
BLOCKS_DIM = 7 * len(BLOCKS)
PROPRIO_DIM = 8  # ee xyz (3), palm roll/pitch/yaw (3), finger opening (1), commanded gripper (1)
