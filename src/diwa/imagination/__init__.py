"""Imagination: batches of imagined episodes that a policy is fine-tuned and judged in, with no simulator.

  base.py    the ImaginedEnv protocol, the step it returns, episode runners
  prior.py   the RSSM prior's imagination (the paper's)
  state.py   the state dynamics' imagination, filtered by the RSSM posterior (the default)
  starts.py  where imagined episodes start
  build.py   the reward and the whole imagination from params (what every stage and probe uses)
"""
from diwa.imagination.base import (ChunkFn, DreamStep, ImaginedEnv, RewardFn, filtered_successes, imagine_episodes,
                                   replay_chunks)
from diwa.imagination.build import Imagination, build_imagination, build_reward
from diwa.imagination.prior import DreamEnv, imagined_successes, replayed_successes
from diwa.imagination.starts import demo_starts
from diwa.imagination.state import StateDreamEnv, state_imagined_successes

__all__ = ["ChunkFn", "DreamEnv", "DreamStep", "Imagination", "ImaginedEnv", "RewardFn", "StateDreamEnv",
           "build_imagination", "build_reward", "demo_starts", "filtered_successes", "imagine_episodes",
           "imagined_successes", "replay_chunks", "replayed_successes", "state_imagined_successes"]
