"""Feature maps sampled by several `feature_sampling` calls, with one feature-gradient buffer for all of them.

DETR3D's six decoder layers all sample the same FPN levels. Called plainly, every call's backward returns a
dense gradient of every level (189 MB at the paper's configuration) and autograd then adds them up: six
allocations and five full-size additions per training step. Wrapping the levels in `SharedFeatures` makes
each call scatter its taps into one buffer per level, allocated once, and hands that buffer to autograd when
the last call's backward has run. Gradients are the same; only where they are summed changes.

The scatter runs in its own graph node (`_Scatter`, one per call) between the call and the levels: the call's
backward passes its output gradient to it through the graph, so the scatter runs exactly in the backward passes
that reach the features (not in `torch.autograd.grad(loss, [points])`, `backward(inputs=[weights])`, ...), and
every pass fills and hands over a buffer of its own.

    shared = SharedFeatures(feats)
    for layer in layers:
        out, mask = feature_sampling(shared, points, lidar2img, image_size, weights=w)

In-place changes of the levels behave as with plain calls: a call reads the levels as they are when it is
made (the wrapper keeps aliases, not copies), and a backward through a call made before an in-place change of a
level raises autograd's "modified by an inplace operation" error, word for word the plain call's (every call
saves the levels as autograd saved tensors, which check their version counters).

Eager, first-order autograd only (the buffer lives outside the graph): under torch.compile, or for a double
backward, pass the tensors themselves.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from detr3d_ops._validation import OpArgs, SamplingArgs, autocast_to_float32, check_tensors


class SharedFeatures:
    """L feature levels (B, N, C, H_l, W_l) that several sampling calls read; see the module docstring."""

    def __init__(self, feats: Sequence[torch.Tensor]) -> None:
        if isinstance(feats, torch.Tensor) or not isinstance(feats, Sequence):
            raise TypeError(
                f"feats: expected a list of L tensors (B, N, C, H_l, W_l), got {type(feats).__name__}"
            )
        self.inputs = tuple(autocast_to_float32(feats))
        if not self.inputs:
            raise ValueError("feats: expected at least one feature level, got an empty sequence")
        # Aliases, not copies: every call reads the levels as they are then, as a plain call does (the op
        # copies a level that is not dense, call by call, exactly as in a plain call).
        self.feats = tuple(f.detach() for f in self.inputs)
        self._dense = tuple(_is_dense(f) for f in self.inputs)  # strides: in-place changes keep them
        # Per backward pass (graph task) while it scatters: its buffer, one per level. None between passes.
        self._grads: dict[int, list[torch.Tensor]] | None = None
        self._token: torch.Tensor | None = None
        if torch.is_grad_enabled() and any(f.requires_grad for f in self.inputs):
            self._token = _Gather.apply(self, *self.inputs)

    def __len__(self) -> int:
        return len(self.inputs)

    def sample(self, args: SamplingArgs) -> tuple[torch.Tensor, torch.Tensor]:
        """One sampling call on normalised arguments (their `feats` are ignored: these levels are used)."""
        check_tensors(self.feats, args.reference_points, args.lidar2img, args.weights)
        op_args = args.op_args(feats=self.feats)
        if self._token is None:  # no feature gradients wanted: the plain op (points/weights keep theirs)
            return torch.ops.detr3d_ops.feature_sampling(*op_args)
        points, lidar2img, weights = op_args.reference_points, op_args.lidar2img, op_args.weights
        # Detached: the scatter node must lead to the levels only, so that only passes reaching them run it.
        detached = (t.detach() if t is not None else None for t in (points, lidar2img, weights))
        link = _Scatter.apply(self, self._token, op_args.scalars(), *detached)
        return _SharedSample.apply(self, link, points, lidar2img, weights, op_args.scalars())

    def _accumulate(self, grad_out: torch.Tensor, args: OpArgs) -> None:
        if self._grads is None:
            self._grads = {}
        task = _graph_task()
        if task not in self._grads:  # the first call of this pass: its buffers, laid out as the levels
            self._grads[task] = [torch.zeros_like(f) for f in args.feats]
        grads = self._grads[task]
        torch.ops.detr3d_ops.feature_sampling_accumulate_grad(grads, grad_out, *args)

    def _take_grads(self) -> list[torch.Tensor] | None:
        """This pass's buffers (None if none of its calls reached the levels), released."""
        grads = self._grads.pop(_graph_task(), None) if self._grads else None
        if not self._grads:
            self._grads = None
        return grads


def _graph_task() -> int:
    """The running backward pass: a pass that stopped half-way (an exception) leaves its partial buffer behind
    under its own key instead of adding it to the next pass's gradients; concurrent passes stay apart."""
    return torch._C._current_graph_task_id()


def _is_dense(t: torch.Tensor) -> bool:
    """Non-overlapping and dense in some dimension order (what the op reads without copying)."""
    expected = 1
    for d in sorted(range(t.dim()), key=t.stride):
        if t.shape[d] == 1:
            continue
        if t.stride(d) != expected:
            return False
        expected *= t.shape[d]
    return True


def _save_call(ctx, shared: SharedFeatures, scalars: OpArgs, points, lidar2img, weights) -> None:
    """Saves a call's tensors for its backward, the levels too, in the plain op's order (points, matrices,
    weights, levels): autograd's saved tensors then refuse a backward after an in-place change of any of them
    with its own error, word for word the plain call's."""
    ctx.shared, ctx.scalars, ctx.has_weights = shared, scalars, weights is not None
    ctx.save_for_backward(points, lidar2img, *((weights,) if weights is not None else ()), *shared.inputs)


def _saved_call(ctx) -> OpArgs:
    """The op arguments `_save_call` saved (checked against in-place changes as they are unpacked)."""
    points, lidar2img, *rest = ctx.saved_tensors
    weights = rest.pop(0) if ctx.has_weights else None
    return ctx.scalars.with_tensors([f.detach() for f in rest], points, lidar2img, weights)


class _Gather(torch.autograd.Function):
    """Ties the levels to a scalar token every call's `_Scatter` consumes; its backward runs after all of
    theirs in a pass and hands that pass's buffers to the levels."""

    @staticmethod
    def forward(ctx, shared: SharedFeatures, *feats: torch.Tensor) -> torch.Tensor:
        ctx.shared = shared
        return feats[0].new_zeros(())

    @staticmethod
    def backward(ctx, _grad_token: torch.Tensor):
        grads = ctx.shared._take_grads()
        return (None, *(grads if grads is not None else [None] * len(ctx.shared.inputs)))


class _Scatter(torch.autograd.Function):
    """One call's feature-gradient node: token -> link (a zero-stride (B, Q, C) stand-in for the levels) ->
    the call. The call's backward gives it the output gradient through the graph; it scatters the taps into
    the pass's buffers. It leads to nothing but the token, so it runs only in passes that reach the levels."""

    @staticmethod
    def forward(ctx, shared, token, scalars: OpArgs, points, lidar2img, weights):
        _save_call(ctx, shared, scalars, points, lidar2img, weights)
        B, Q, _, _ = points.shape
        return token.new_zeros(()).expand(B, Q, shared.feats[0].shape[2])

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        # Grad mode here means create_graph=True: the buffers, filled outside the graph, would have no graph.
        if torch.is_grad_enabled():
            raise NotImplementedError(
                "SharedFeatures: feature gradients with create_graph=True (for a double backward) are not "
                "supported; pass the feature tensors themselves"
            )
        args = _saved_call(ctx)
        # The accumulation takes dense levels only (it must see that the buffers share no memory with them):
        # a level that is not dense is copied, as the plain op's backward copies it.
        dense = [f if d else f.contiguous() for f, d in zip(args.feats, ctx.shared._dense, strict=True)]
        ctx.shared._accumulate(grad_out.contiguous(), args._replace(feats=dense))
        return None, grad_out.new_zeros(()), None, None, None, None


class _SharedSample(torch.autograd.Function):
    """The sampling call: the op's forward, its backward for points, matrices and weights; the output gradient
    goes on to the call's `_Scatter` (the `link` input) for the features."""

    @staticmethod
    def forward(ctx, shared, link, points, lidar2img, weights, scalars: OpArgs):
        args = scalars.with_tensors(shared.feats, points, lidar2img, weights)
        out, mask = torch.ops.detr3d_ops.feature_sampling(*args)
        _save_call(ctx, shared, scalars, points, lidar2img, weights)
        ctx.mark_non_differentiable(mask)
        return out, mask

    @staticmethod
    def backward(ctx, grad_out, _grad_mask):
        args = _saved_call(ctx)
        weights = args.weights
        grad_out = grad_out.contiguous()
        needs = ctx.needs_input_grad
        want = [False, needs[2], needs[3], needs[4] and weights is not None]
        grads = [None, None, None]
        if any(want):
            _, gp, gm, gw = torch.ops.detr3d_ops.feature_sampling_backward(grad_out, *args, want)
            grads = [gp if want[1] else None, gm if want[2] else None, gw if want[3] else None]
        return None, grad_out if needs[1] else None, *grads, None
