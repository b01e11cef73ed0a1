"""Calling the custom ops without torch.library's Python autograd layer when nothing is differentiated."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

import torch
from torch.autograd import forward_ad

R = TypeVar("R")


def records_gradients(differentiable: Sequence[object]) -> bool:
    """Whether autograd must see a call: grad mode is on and an input requires grad, or a compiler traces it."""
    if torch.compiler.is_compiling():
        return True
    if not torch.is_grad_enabled():
        return False
    return any(isinstance(t, torch.Tensor) and t.requires_grad for t in differentiable)


def refuse_dual_inputs(op: Callable[..., object], inputs: Sequence[object]) -> None:
    """The ops have no forward-mode derivative: a dual tensor (torch.autograd.forward_ad) among the inputs is an
    error, where it would otherwise give outputs without tangents."""
    if forward_ad._current_level < 0:  # no dual level open: no input can carry a tangent
        return
    for t in inputs:
        if isinstance(t, torch.Tensor) and forward_ad.unpack_dual(t).tangent is not None:
            raise NotImplementedError(
                f"{op}: forward-mode AD is not supported (an input is a dual tensor of torch.autograd.forward_ad);"
                " use reverse mode (backward / torch.autograd.grad)"
            )


def call_op(op: Callable[..., R], differentiable: Sequence[object], *args: object) -> R:
    """op(*args); without gradients to record, straight to the kernel below autograd, as torch.library's
    autograd kernel itself does in that case, minus its Python layer (about 0.1 ms a call here: 5-10% of the
    paper configuration's forward, and inference runs six calls per frame)."""
    refuse_dual_inputs(op, differentiable)
    if records_gradients(differentiable):
        return op(*args)
    with torch._C._AutoDispatchBelowAutograd():
        return op(*args)
