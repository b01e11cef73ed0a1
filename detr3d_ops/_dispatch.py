"""Calling the custom ops without torch.library's Python autograd layer when nothing is differentiated."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TypeVar

import torch

R = TypeVar("R")


def records_gradients(differentiable: Iterable[object]) -> bool:
    """Whether autograd must see a call: grad mode is on and an input requires grad, or a compiler traces it."""
    if torch.compiler.is_compiling():
        return True
    if not torch.is_grad_enabled():
        return False
    return any(isinstance(t, torch.Tensor) and t.requires_grad for t in differentiable)


def call_op(op: Callable[..., R], differentiable: Iterable[object], *args: object) -> R:
    """op(*args); without gradients to record, straight to the kernel below autograd, as torch.library's
    autograd kernel itself does in that case, minus its Python layer (about 0.1 ms a call here: 5-10% of the
    paper configuration's forward, and inference runs six calls per frame)."""
    if records_gradients(differentiable):
        return op(*args)
    with torch._C._AutoDispatchBelowAutograd():
        return op(*args)
