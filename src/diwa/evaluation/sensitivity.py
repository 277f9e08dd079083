"""Does imagination rank a worse policy below the base? The base policy with Gaussian action noise.

Fine-tuning can only improve what its reward can see. Adding noise to every action of the base
policy makes a policy that is worse for real by a known amount; if the imagined success rate of
that policy hardly drops, the imagined reward cannot tell better chunks from worse ones either.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

ChunkFn = Callable[[torch.Tensor], torch.Tensor]  # condition (B, To, D) -> action chunk (B, Ta, A)


def perturb_chunk(chunk: torch.Tensor, noise: float, low: torch.Tensor, high: torch.Tensor,
                  generator: torch.Generator | None = None) -> torch.Tensor:
    """The chunk (B, Ta, A) plus N(0, noise²) per action (data units; drawn on the generator's device, by default
    torch's CPU RNG), clipped to [low, high] (A,) or scalars; the chunk itself at noise 0."""
    if noise == 0.0:
        return chunk
    where = generator.device if generator is not None else "cpu"
    drawn = torch.randn(chunk.shape, generator=generator, device=where).to(chunk)
    return torch.clamp(chunk + noise * drawn, low.to(chunk), high.to(chunk))


def with_action_noise(act_batch: ChunkFn, noise: float, low: np.ndarray | float,
                      high: np.ndarray | float) -> ChunkFn:
    """`act_batch` with N(0, noise²) added to every action (data units, drawn by torch's CPU RNG), clipped to [low, high]."""
    bounds = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
    return lambda cond: perturb_chunk(act_batch(cond), noise, *bounds)


def sensitivity_summary(base_real: float, base_imagined: float, real: float, imagined: float) -> dict[str, float | None]:
    """Success drops from the base under the perturbation, and imagined drop / real drop (1: imagination sees it all)."""
    real_drop, imagined_drop = base_real - real, base_imagined - imagined
    return {"real_success_rate": real, "imagined_success_rate": imagined, "real_drop": real_drop,
            "imagined_drop": imagined_drop, "drop_ratio": imagined_drop / real_drop if real_drop > 0 else None}
