"""Argument checking and normalisation shared by the fused op, its fake kernel and the reference chain.

Every misuse is reported with the argument's name and the expected vs actual value. The scalars are checked
here on every path; the tensors here for the fake kernels, the reference chain and SharedFeatures, and by the
C++ op itself for a plain CPU call, with the same checks and messages (tests/ops/test_ops.py compares them).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

from detr3d_ops._messages import shown


class OpArgs(NamedTuple):
    """The arguments of ``torch.ops.detr3d_ops.feature_sampling`` in its schema's order; the backward and
    accumulate_grad ops take the same ones after their leading tensors."""

    feats: list[torch.Tensor] | None
    reference_points: torch.Tensor | None
    lidar2img: torch.Tensor | None
    image_height: float
    image_width: float
    pc_range: list[float] | None
    weights: torch.Tensor | None
    eps: float

    def scalars(self) -> OpArgs:
        """The same without the tensors (set to None): what autograd keeps next to the saved tensors."""
        return self._replace(feats=None, reference_points=None, lidar2img=None, weights=None)

    def with_tensors(
        self,
        feats: Sequence[torch.Tensor],
        reference_points: torch.Tensor,
        lidar2img: torch.Tensor,
        weights: torch.Tensor | None,
    ) -> OpArgs:
        """These scalars with the given tensors."""
        return self._replace(
            feats=list(feats), reference_points=reference_points, lidar2img=lidar2img, weights=weights
        )


@dataclass(frozen=True)
class SamplingArgs:
    """Checked inputs in canonical form (the reference chain's): points (B, Q, P, 3), weights
    (B, Q, N, P, L, G) or None. The op also takes (B, Q, 3) points and (B, Q, N, P, L) weights."""

    feats: tuple[torch.Tensor, ...]
    reference_points: torch.Tensor
    lidar2img: torch.Tensor
    image_height: float
    image_width: float
    pc_range: tuple[float, ...] | None
    weights: torch.Tensor | None
    eps: float

    def op_args(self, feats: Sequence[torch.Tensor] | None = None) -> OpArgs:
        """The op's arguments for these inputs; `feats` replaces the levels when given."""
        return OpArgs(
            feats=list(self.feats if feats is None else feats),
            reference_points=self.reference_points,
            lidar2img=self.lidar2img,
            image_height=self.image_height,
            image_width=self.image_width,
            pc_range=list(self.pc_range) if self.pc_range is not None else None,
            weights=self.weights,
            eps=self.eps,
        )


def _finite(value: float) -> bool:
    # Comparisons rather than math.isfinite, so that torch.compile can trace symbolic floats.
    return -math.inf < value < math.inf


def _is_real(value: object) -> bool:
    # The exact types first: the numbers.Real check is an abstract-class lookup, slow next to a small op call.
    return (
        type(value) is float
        or type(value) is int
        or (not isinstance(value, bool) and isinstance(value, numbers.Real))
    )


def _is_sequence(value: object) -> bool:
    return isinstance(value, (list, tuple)) or (
        not isinstance(value, (str, bytes, torch.Tensor)) and isinstance(value, Sequence)
    )


def _float(value: object) -> float:
    """float(value), with ints too large for a float as infinities (which the checks then refuse by name)."""
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def _positive_finite(name: str, value: object) -> float:
    if not _is_real(value):
        raise TypeError(f"{name}: expected a real number, got {type(value).__name__}")
    number = _float(value)
    if not (_finite(number) and number > 0):
        too_big_for_float = isinstance(value, numbers.Integral) and not _finite(number)
        raise ValueError(
            f"{name}: expected a positive finite number, got {shown(value) if too_big_for_float else number}"
        )
    return number


def _image_size(image_size: object) -> tuple[float, float]:
    if isinstance(image_size, torch.Tensor):
        image_size = image_size.tolist()
    if not _is_sequence(image_size) or len(image_size) != 2:
        raise ValueError(
            f"image_size: expected (H_img, W_img), two positive numbers, got {shown(image_size)}"
        )
    return _positive_finite("image_size[0] (H_img)", image_size[0]), _positive_finite(
        "image_size[1] (W_img)", image_size[1]
    )


def _pc_range(pc_range: object) -> tuple[float, ...] | None:
    if pc_range is None:
        return None
    if isinstance(pc_range, torch.Tensor):
        pc_range = pc_range.tolist()
    if not _is_sequence(pc_range) or len(pc_range) != 6:
        raise ValueError(
            f"pc_range: expected None or 6 numbers (x_min, y_min, z_min, x_max, y_max, z_max), got {shown(pc_range)}"
        )
    values = []
    for i, v in enumerate(pc_range):
        value = _float(v) if _is_real(v) else math.nan
        if not _finite(value):
            raise ValueError(f"pc_range[{i}]: expected a finite number, got {shown(v)}")
        values.append(value)
    for axis, name in enumerate("xyz"):
        if not values[axis] < values[axis + 3]:
            raise ValueError(
                f"pc_range: expected {name}_min < {name}_max, got {values[axis]} and {values[axis + 3]}"
            )
    return tuple(values)


def _tensor(name: str, value: object) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
    if not value.dtype.is_floating_point:
        raise TypeError(f"{name}: expected a floating-point tensor (float32 or float64), got {value.dtype}")
    return value


def points_per_query(reference_points: torch.Tensor) -> int:
    """P of (B, Q, P, 3) points; 1 for (B, Q, 3)."""
    return reference_points.shape[2] if reference_points.dim() == 4 else 1


def check_tensors(
    feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    weights: torch.Tensor | None,
) -> None:
    """Check the op's tensors: points (B, Q, 3) or (B, Q, P, 3), weights None, (B, Q, N, P, L) or
    (B, Q, N, P, L, G). The C++ op makes the same checks, in the same order and with the same messages, for a
    plain CPU call (csrc/feature_sampling_op.cpp); these serve the fake kernels and the reference chain."""
    if not _is_sequence(feats):
        raise TypeError(
            f"feats: expected a list of L tensors (B, N, C, H_l, W_l), got {type(feats).__name__}"
        )
    if len(feats) == 0:
        raise ValueError("feats: expected at least one feature level, got an empty sequence")
    first = _tensor("feats[0]", feats[0])
    if first.dim() != 5:
        raise ValueError(f"feats[0]: expected a 5-D tensor (B, N, C, H, W), got shape {tuple(first.shape)}")
    if first.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"feats[0]: expected float32 or float64, got {first.dtype}")
    dtype, device = first.dtype, first.device
    B, N, C = first.shape[:3]
    for level, feat in enumerate(feats):
        name = f"feats[{level}]"
        feat = _tensor(name, feat)
        shape = tuple(feat.shape)
        if len(shape) != 5:
            raise ValueError(f"{name}: expected a 5-D tensor (B, N, C, H, W), got shape {shape}")
        if feat.dtype != dtype:
            raise TypeError(f"{name}: expected dtype {dtype} like feats[0], got {feat.dtype}")
        if level > 0 and feat.device != device:
            raise ValueError(f"{name}: expected device {device} like feats[0], got {feat.device}")
        if shape[:3] != (B, N, C):
            raise ValueError(f"{name}: expected (B, N, C) = {(B, N, C)} like feats[0], got {shape[:3]}")
        if shape[3] < 1 or shape[4] < 1:
            raise ValueError(f"{name}: expected H and W >= 1, got shape {shape}")

    def same(name: str, t: torch.Tensor) -> None:
        if t.dtype != dtype:
            raise TypeError(f"{name}: expected dtype {dtype} like feats, got {t.dtype}")
        if t.device != device:
            raise ValueError(f"{name}: expected device {device} like feats, got {t.device}")

    points = _tensor("reference_points", reference_points)
    if points.dim() not in (3, 4) or points.shape[0] != B or points.shape[-1] != 3:
        raise ValueError(
            f"reference_points: expected shape (B={B}, Q, 3) or (B={B}, Q, P, 3), got {tuple(points.shape)}"
        )
    same("reference_points", points)
    Q, P = points.shape[1], points_per_query(points)
    matrices = _tensor("lidar2img", lidar2img)
    if tuple(matrices.shape) != (B, N, 4, 4):
        raise ValueError(f"lidar2img: expected shape (B={B}, N={N}, 4, 4), got {tuple(matrices.shape)}")
    same("lidar2img", matrices)
    if weights is not None:
        w = _tensor("weights", weights)
        L = len(feats)
        if (
            w.dim() not in (5, 6)
            or tuple(w.shape[:5]) != (B, Q, N, P, L)
            or (w.dim() == 6 and w.shape[5] < 1)
        ):
            raise ValueError(
                f"weights: expected shape (B, Q, N, P, L) = {(B, Q, N, P, L)} or (B, Q, N, P, L, G), "
                f"got {tuple(w.shape)}"
            )
        G = w.shape[5] if w.dim() == 6 else 1
        if C % G != 0:
            raise ValueError(f"weights: the group count G={G} must divide the channel count C={C}")
        same("weights", w)


def check_scalars(
    image_size: Sequence[float], pc_range: Sequence[float] | None, eps: float
) -> tuple[float, float, tuple[float, ...] | None, float]:
    """The public scalar arguments as the op takes them: (image_height, image_width, pc_range, eps)."""
    height, width = _image_size(image_size)
    return height, width, _pc_range(pc_range), _positive_finite("eps", eps)


def normalize(
    feats: Sequence[torch.Tensor],
    reference_points: torch.Tensor,
    lidar2img: torch.Tensor,
    image_size: Sequence[float],
    pc_range: Sequence[float] | None,
    weights: torch.Tensor | None,
    eps: float,
) -> SamplingArgs:
    """Validate the public arguments and bring them into the canonical form (the reference chain's)."""
    height, width, pc_range, eps = check_scalars(image_size, pc_range, eps)
    check_tensors(feats, reference_points, lidar2img, weights)
    points = reference_points.unsqueeze(2) if reference_points.dim() == 3 else reference_points
    if weights is not None and weights.dim() == 5:
        weights = weights.unsqueeze(-1)
    return SamplingArgs(
        feats=tuple(feats),
        reference_points=points,
        lidar2img=lidar2img,
        image_height=height,
        image_width=width,
        pc_range=pc_range,
        weights=weights,
        eps=eps,
    )


_LOW_PRECISION = (torch.bfloat16, torch.float16)


def autocast_to_float32(values: Sequence[object]) -> list[object]:
    """Autocast's float32 policy for the op: under autocast (mixed precision) bfloat16/float16 tensors are
    computed in float32, the op's lowest precision; the cast is differentiable, so their gradients come
    back in their own dtype. Outside autocast, and for anything but tensors, nothing changes (the checks
    then name the argument)."""

    def low(t: object) -> bool:
        return isinstance(t, torch.Tensor) and t.dtype in _LOW_PRECISION

    if not any(low(t) and torch.is_autocast_enabled(t.device.type) for t in values):
        return list(values)
    return [t.float() if low(t) else t for t in values]
