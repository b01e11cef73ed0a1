"""`RenderCache`: rendered samples of the embedded dataset kept in memory, up to a byte bound.

Why: a sample costs ~30-60 ms to ray-cast and shade, and training visits each one several times (the demo's
700 training samples about three times in 20 minutes). Rendering is a pure function of (seed, split, index)
(`SyntheticNuScenes`), so a kept render is the render: later visits cost only the normalisation.

What is kept is the uint8 pictures (N, h, w, 3) and the annotations, not the normalised float32 images (4x
the bytes); augmentation acts on the batch after loading, so it is never cached. The bound counts the
payload of the kept arrays (`entry_bytes`); once the next entry would pass it, later indices are rendered
on every visit (first come, first kept: under the shuffled stream every index is equally likely to be in,
and nothing is evicted). Each process holds its own cache (every DataLoader worker, every torchrun rank).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

__all__ = ["CachedRender", "RenderCache", "entry_bytes"]


@dataclass(frozen=True)
class CachedRender:
    """What `SyntheticNuScenes.__getitem__` needs of a render: ``raw`` uint8 RGB (N, h, w, 3) before
    padding, and the ``annotations`` (gt tensors, meta) as `SyntheticNuScenes.render_sample` gave them."""

    raw: np.ndarray
    annotations: dict[str, Any]


def _payload_bytes(value: Any) -> int:
    """Bytes of the arrays and tensors in ``value`` (nested dicts / lists); other values count 0."""
    if isinstance(value, np.ndarray):
        return value.nbytes
    if isinstance(value, torch.Tensor):
        return value.element_size() * value.numel()
    if isinstance(value, dict):
        return sum(_payload_bytes(v) for v in value.values())
    if isinstance(value, list | tuple):
        return sum(_payload_bytes(v) for v in value)
    return 0


def entry_bytes(entry: CachedRender) -> int:
    """The bytes an entry counts against the bound: its pictures plus its annotations' arrays."""
    return entry.raw.nbytes + _payload_bytes(entry.annotations)


class RenderCache:
    """Index -> `CachedRender`, holding at most ``max_bytes`` of payload (`entry_bytes`); 0 keeps nothing."""

    def __init__(self, max_bytes: int) -> None:
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 0:
            raise ValueError(f"max_bytes: expected a non-negative int, got {max_bytes!r}")
        self.max_bytes = max_bytes
        self.bytes = 0
        self._entries: dict[int, CachedRender] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, index: int) -> CachedRender | None:
        return self._entries.get(index)

    def put(self, index: int, entry: CachedRender) -> bool:
        """Keep ``entry`` if it fits under the bound; returns whether it was kept."""
        size = entry_bytes(entry)
        if index in self._entries or self.bytes + size > self.max_bytes:
            return False
        self._entries[index] = entry
        self.bytes += size
        return True
