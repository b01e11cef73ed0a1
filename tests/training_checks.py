"""Comparing two training runs that should be the same run.

Bitwise equality is not available: the CPU BLAS behind nn.Linear returns results that depend on the memory
alignment of its operands (measured: every few identical runs in one process, the first Linear of the head
already differs in the last bit), and Adam turns such noise in near-zero gradients into lr-sized steps of
either sign. So runs are compared by their updates (state - initial state): equal runs differ by a few
percent at most, a real difference (other samples, another schedule, a lost optimiser state) by far more.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch


def read_log(path: Path) -> list[dict]:
    """The records of a training run's log.jsonl (a run directory or the file itself)."""
    path = Path(path)
    if path.is_dir():
        path = path / "log.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()]


def key_bias_slices(state: dict[str, torch.Tensor]) -> dict[str, slice]:
    """The key part of each attention in-projection bias: softmax ignores it, so its exact gradient is 0 and
    all its updates are amplified rounding noise. Not comparable."""
    out = {}
    for key, value in state.items():
        if key.endswith("self_attn.in_proj_bias"):
            e = value.shape[0] // 3
            out[key] = slice(e, 2 * e)
    return out


def assert_same_training(
    got: dict[str, torch.Tensor],
    expected: dict[str, torch.Tensor],
    initial: dict[str, torch.Tensor],
    per_tensor: float = 0.1,
    overall: float = 0.05,
) -> float:
    """Model state dicts ``got`` and ``expected`` trained from ``initial``: integer buffers equal, float
    tensors whose update is zero equal, every other tensor's update within ``per_tensor`` (relative norm)
    and all updates together within ``overall``. Returns the overall relative difference."""
    assert got.keys() == expected.keys()
    skip = key_bias_slices(expected)
    diff_sq = update_sq = 0.0
    for key, value in expected.items():
        other, start = got[key], initial[key]
        if not value.is_floating_point():
            assert torch.equal(other, value), key
            continue
        if key in skip:
            keep = torch.ones(value.shape[0], dtype=torch.bool)
            keep[skip[key]] = False
            value, other, start = value[keep], other[keep], start[keep]
        update = float((value - start).norm())
        if update == 0.0:  # frozen (e.g. FrozenBatchNorm statistics): must stay equal too
            assert torch.equal(other, value), key
            continue
        difference = float((other - value).norm())
        assert difference < per_tensor * update, f"{key}: updates differ by {difference / update:.1%}"
        diff_sq += difference**2
        update_sq += update**2
    total = (diff_sq / update_sq) ** 0.5
    assert total < overall, f"updates differ by {total:.1%} over all tensors"
    return total


def assert_same_moments(
    got: dict, expected: dict, relative: float, names: tuple[str, ...] = ("exp_avg", "exp_avg_sq")
) -> float:
    """Adam states (``optimizer.state_dict()["state"]``) ``got`` and ``expected`` hold the same moments:
    per parameter and moment, the difference's norm within ``relative`` of the expected moment's norm (a
    norm, not elementwise: rounding noise moves single near-zero entries by large factors). Returns the
    largest relative difference."""
    assert got.keys() == expected.keys() and len(expected) > 0
    worst = 0.0
    for index, moments in expected.items():
        for name in names:
            ref, other = moments[name], got[index][name]
            scale = float(ref.norm())
            if scale == 0.0:  # no gradient yet (e.g. behind a zero-initialised layer): none in both
                assert not other.any(), f"{name} of parameter {index}: expected 0"
                continue
            difference = float((other - ref).norm()) / scale
            assert difference <= relative, f"{name} of parameter {index} differs by {difference:.2e}"
            worst = max(worst, difference)
    return worst
