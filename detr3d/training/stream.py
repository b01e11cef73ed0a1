"""The endless, seeded, exactly resumable stream of training samples (the role of DistributedSampler)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

__all__ = ["SampleStream", "mix"]


def mix(*parts: int) -> int:
    """A 63-bit seed from integers (SeedSequence hashing: nearby inputs give unrelated seeds)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, np.uint64)[0]) >> 1


class SampleStream(torch.utils.data.Sampler[int]):
    """Endless sample indices: epoch e is a permutation drawn from ``(seed, e)``; starts at sample ``start``
    of that global stream.

    With ``world_size`` ranks: each step consumes ``world_size * batch_size`` consecutive samples of the
    global stream and rank r gets the r-th block of ``batch_size``, so the ranks together see exactly the
    batches of one process with ``batch_size * world_size``.
    """

    def __init__(
        self,
        num_samples: int,
        seed: int,
        start: int = 0,
        rank: int = 0,
        world_size: int = 1,
        batch_size: int = 1,
    ) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank: expected 0 <= rank < world_size={world_size}, got {rank}")
        self.num_samples, self.seed, self.start = num_samples, seed, start
        self.rank, self.world_size, self.batch_size = rank, world_size, batch_size

    def __iter__(self) -> Iterator[int]:
        epoch, offset = divmod(self.start, self.num_samples)
        position = 0  # samples of the global stream since ``start``
        while True:
            gen = torch.Generator().manual_seed(mix(self.seed, epoch, 0))
            for index in torch.randperm(self.num_samples, generator=gen)[offset:].tolist():
                if (position // self.batch_size) % self.world_size == self.rank:
                    yield index
                position += 1
            epoch, offset = epoch + 1, 0

    def __len__(self) -> int:  # pragma: no cover - endless; DataLoader does not need it
        raise TypeError("an endless sampler has no length")
