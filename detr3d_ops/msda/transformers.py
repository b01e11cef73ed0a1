"""Drop-ins for the multi-scale deformable attention of `transformers` (Deformable DETR, RT-DETR, Mask2Former, ...).

`transformers` computes MSDA in two forms, both plain PyTorch on a CPU (its hub kernel declares cuda and rocm):

* a layer, `@use_kernel_forward_from_hub("MultiScaleDeformableAttention") class MultiScaleDeformableAttention`,
  copied into each of deformable_detr, grounding_dino, mm_grounding_dino, rt_detr, rf_detr, lw_detr,
  omdet_turbo, pp_doclayout_v2 / v3 / v4 and held by every attention block as `self.attn`;
* a function: `multi_scale_deformable_attention(value, value_spatial_shapes, sampling_locations,
  attention_weights)` in mask2former and oneformer, and `multi_scale_deformable_attention_v2(..., num_points_list,
  method)` in rt_detr_v2 (called by name), d_fine and deimv2 (held by each attention block as
  `self.ms_deformable_attn_core`).

This module gives each form computed by the fused op, and `use_in_transformers(model)`, which makes a model built
by an unmodified `transformers` use them on the CPU and returns a handle whose `remove()` undoes it. The
`transformers` package itself is never imported here: a model's classes and modules are found from the model.
"""

from __future__ import annotations

import functools
import sys
import threading
from collections.abc import Callable, Sequence
from types import ModuleType

import torch
from torch import nn

from detr3d_ops.msda.op import multi_scale_deformable_attention as _msda_op

__all__ = [
    "KernelsLayerRepository",
    "MultiScaleDeformableAttention",
    "TransformersPatch",
    "kernels_mapping",
    "multi_scale_deformable_attention",
    "multi_scale_deformable_attention_v2",
    "use_in_transformers",
]

LAYER_NAME = "MultiScaleDeformableAttention"
_FUNCTION_NAMES = ("multi_scale_deformable_attention", "multi_scale_deformable_attention_v2")
_INSTANCE_ATTRIBUTE = "ms_deformable_attn_core"  # d_fine, deimv2: the v2 function, captured in __init__


class MultiScaleDeformableAttention(nn.Module):
    """The layer of `transformers`' hub kernel (`kernels-community/deformable-detr`), on the fused op.

    forward(value (bs, num_keys, heads, head_dim), value_spatial_shapes (L, 2) int, value_spatial_shapes_list
    [(H, W)] * L, level_start_index (L,) int, sampling_locations (bs, Q, heads, L, P, 2) in [0, 1],
    attention_weights (bs, Q, heads, L, P), im2col_step) -> (bs, Q, heads * head_dim), as transformers' layer.
    The levels are placed by the two tensors, as the hub kernel does (transformers builds the list from the
    same numbers); `im2col_step` (the CUDA kernel's batch chunking) does not change the result and is ignored.

    Stateless, with nothing but `forward`, so that the `kernels` library accepts it as a layer for its mapping
    (see `kernels_mapping`); its forward then runs bound to transformers' own module. On other devices the op
    runs its plain-PyTorch path (the same semantics).
    """

    can_torch_compile = True  # a custom op with a fake kernel
    has_backward = True

    def forward(
        self,
        value: torch.Tensor,
        value_spatial_shapes: torch.Tensor,
        value_spatial_shapes_list: Sequence[tuple[int, int]],
        level_start_index: torch.Tensor,
        sampling_locations: torch.Tensor,
        attention_weights: torch.Tensor,
        im2col_step: int,
    ) -> torch.Tensor:
        return _msda_op(value, value_spatial_shapes, level_start_index, sampling_locations, attention_weights)


def multi_scale_deformable_attention(
    value: torch.Tensor,
    value_spatial_shapes: torch.Tensor | Sequence[Sequence[int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """mask2former's / oneformer's `multi_scale_deformable_attention(...)`, computed by the op.

    value (bs, num_keys, heads, head_dim) holds the levels one after the other (num_keys = the sum of their
    H * W, as transformers' `value.split` requires); value_spatial_shapes (L, 2) as a tensor or a list of (H, W);
    sampling_locations (bs, Q, heads, L, P, 2) in [0, 1]; attention_weights (bs, Q, heads, L, P). Returns
    (bs, Q, heads * head_dim). (Named as in transformers; `detr3d_ops.msda.multi_scale_deformable_attention` is
    the op itself, which takes level_start_index too.)
    """
    shapes, starts = _levels(value, value_spatial_shapes)
    return _msda_op(value, shapes, starts, sampling_locations, attention_weights)


def multi_scale_deformable_attention_v2(
    value: torch.Tensor,
    value_spatial_shapes: torch.Tensor | Sequence[Sequence[int]],
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    num_points_list: Sequence[int],
    method: str = "default",
) -> torch.Tensor:
    """rt_detr_v2's / d_fine's / deimv2's `multi_scale_deformable_attention_v2(...)`.

    The points of all levels lie along one dim: sampling_locations (bs, Q, heads, sum(num_points_list), 2),
    attention_weights (bs, Q, heads, sum(num_points_list)); level l owns num_points_list[l] of them, in order.
    method "default" is bilinear sampling (the op; levels with fewer points are padded with samples that do not
    count); "discrete" reads the nearest pixel, clamped into the map (plain PyTorch: its locations get no
    gradient, as in transformers). Returns (bs, Q, heads * head_dim).
    """
    shapes, starts = _levels(value, value_spatial_shapes)
    points = _points_per_level(num_points_list, shapes.shape[0], sampling_locations, attention_weights)
    if method == "default":
        locations, weights = _pad_points(sampling_locations, attention_weights, points)
        return _msda_op(value, shapes, starts, locations, weights)
    if method == "discrete":
        return _discrete(value, shapes.tolist(), sampling_locations, attention_weights, points)
    raise ValueError(f"method: expected 'default' or 'discrete', got {method!r}")


def _levels(
    value: torch.Tensor, value_spatial_shapes: torch.Tensor | Sequence[Sequence[int]]
) -> tuple[torch.Tensor, torch.Tensor]:
    """spatial_shapes (L, 2) int64 on value's device and level_start_index for levels one after the other,
    checked to cover value's num_keys exactly (transformers' `value.split` needs it)."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"value: expected a torch.Tensor, got {type(value).__name__}")
    if isinstance(value_spatial_shapes, torch.Tensor):
        if value_spatial_shapes.is_floating_point() or value_spatial_shapes.is_complex():
            raise TypeError(
                f"value_spatial_shapes: expected an integer tensor or a list of (H, W), got {value_spatial_shapes.dtype}"
            )
        rows = value_spatial_shapes.tolist()
    elif isinstance(value_spatial_shapes, Sequence):
        rows = [list(row) if isinstance(row, Sequence) else row for row in value_spatial_shapes]
    else:
        raise TypeError(
            f"value_spatial_shapes: expected an integer tensor or a list of (H, W), got {type(value_spatial_shapes).__name__}"
        )
    if (
        not rows
        or not all(isinstance(row, list) and len(row) == 2 for row in rows)
        or not all(isinstance(n, int) and not isinstance(n, bool) for row in rows for n in row)
    ):
        raise ValueError(
            f"value_spatial_shapes: expected (num_levels >= 1, 2) integers (H, W), got {_brief(value_spatial_shapes)}"
        )
    shapes = torch.tensor(rows, dtype=torch.int64, device=value.device)
    sizes = shapes[:, 0] * shapes[:, 1]
    if value.dim() == 4 and sum(h * w for h, w in rows) != value.shape[1]:
        raise ValueError(
            f"value_spatial_shapes: the levels' H * W sum to {sum(h * w for h, w in rows)}, expected value's "
            f"num_keys = {value.shape[1]} (the levels lie one after the other)"
        )
    return shapes, torch.cumsum(sizes, 0) - sizes


def _brief(x: object) -> str:
    text = repr(x.tolist() if isinstance(x, torch.Tensor) else x)
    return text if len(text) <= 80 else text[:77] + "..."


def _points_per_level(
    num_points_list: Sequence[int], num_levels: int, locations: torch.Tensor, weights: torch.Tensor
) -> list[int]:
    if isinstance(num_points_list, torch.Tensor):
        num_points_list = num_points_list.tolist()
    points = list(num_points_list) if isinstance(num_points_list, Sequence) else None
    if (
        points is None
        or len(points) != num_levels
        or not all(isinstance(p, int) and not isinstance(p, bool) and p >= 0 for p in points)
    ):
        raise ValueError(
            f"num_points_list: expected {num_levels} point counts >= 0 (one per level of value_spatial_shapes), "
            f"got {_brief(num_points_list)}"
        )
    for name, t, rank in (("sampling_locations", locations, 5), ("attention_weights", weights, 4)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
        if t.dim() != rank or t.shape[3] != sum(points) or (rank == 5 and t.shape[4] != 2):
            expected = "(bs, num_queries, num_heads, sum(num_points_list)" + (", 2)" if rank == 5 else ")")
            raise ValueError(
                f"{name}: expected shape {expected} with sum(num_points_list) = {sum(points)}, got {tuple(t.shape)}"
            )
    return points


def _pad_points(
    locations: torch.Tensor, weights: torch.Tensor, points: list[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """(bs, Q, heads, sum(P_l), 2), (bs, Q, heads, sum(P_l)) -> (bs, Q, heads, L, max P_l, 2), (..., L, max P_l).

    Levels with fewer points get samples at x = y = -1 (w = -W - 0.5 < -1: outside the counting window, nothing
    read) of weight 0; these constants take no gradient."""
    bs, Q, heads = locations.shape[:3]
    P = max(points)
    if all(p == P for p in points):
        return locations.unflatten(3, (len(points), P)), weights.unflatten(3, (len(points), P))
    padded_locations, padded_weights = [], []
    for loc, w in zip(locations.split(points, dim=3), weights.split(points, dim=3), strict=True):
        pad = P - loc.shape[3]
        padded_locations.append(torch.cat([loc, loc.new_full((bs, Q, heads, pad, 2), -1.0)], dim=3))
        padded_weights.append(torch.cat([w, w.new_zeros((bs, Q, heads, pad))], dim=3))
    return torch.stack(padded_locations, dim=3), torch.stack(padded_weights, dim=3)


def _discrete(
    value: torch.Tensor,
    shapes: list[list[int]],
    locations: torch.Tensor,
    weights: torch.Tensor,
    points: list[int],
) -> torch.Tensor:
    """method "discrete": the pixel (x, y) = (int(loc_x W + 0.5), int(loc_y H + 0.5)) (truncated toward zero),
    each clamped into the map, weighted and summed over every level's points."""
    bs, K, heads, D = value.shape
    Q = locations.shape[1]
    by_head = value.transpose(1, 2)  # (bs, heads, K, D)
    out = value.new_zeros((bs, heads, Q, D))
    start = 0
    for (H, W), loc, w in zip(
        shapes, locations.split(points, dim=3), weights.split(points, dim=3), strict=True
    ):
        x = (loc[..., 0] * W + 0.5).to(torch.int64).clamp(0, W - 1)
        y = (loc[..., 1] * H + 0.5).to(torch.int64).clamp(0, H - 1)
        keys = (start + y * W + x).transpose(1, 2).flatten(2)  # (bs, heads, Q * P_l)
        samples = by_head.gather(2, keys[..., None].expand(-1, -1, -1, D)).unflatten(2, (Q, loc.shape[3]))
        out = out + (samples * w.transpose(1, 2)[..., None]).sum(3)
        start += H * W
    return out.transpose(1, 2).reshape(bs, Q, heads * D)


# --- use_in_transformers -------------------------------------------------------------------------------------


def _on_cpu(*tensors: object) -> bool:
    return all(not isinstance(t, torch.Tensor) or t.device.type == "cpu" for t in tensors)


class _CpuLayer(MultiScaleDeformableAttention):
    """What `use_in_transformers` puts in place of one of transformers' layers: the op for CPU tensors, the
    original module (kept outside the module tree: it has no parameters or buffers) for any other device."""

    def __init__(self, original: nn.Module) -> None:
        super().__init__()
        object.__setattr__(self, "original", original)

    def forward(
        self,
        value: torch.Tensor,
        value_spatial_shapes: torch.Tensor,
        value_spatial_shapes_list: Sequence[tuple[int, int]],
        level_start_index: torch.Tensor,
        sampling_locations: torch.Tensor,
        attention_weights: torch.Tensor,
        im2col_step: int,
    ) -> torch.Tensor:
        args = (value, value_spatial_shapes, value_spatial_shapes_list, level_start_index)
        args += (sampling_locations, attention_weights, im2col_step)
        if _on_cpu(value, value_spatial_shapes, level_start_index, sampling_locations, attention_weights):
            return super().forward(*args)
        return self.original(*args)

    def extra_repr(self) -> str:
        return f"detr3d_ops on CPU, else {type(self.original).__module__}.{type(self.original).__qualname__}"


def _dispatcher(original: Callable[..., torch.Tensor], name: str) -> Callable[..., torch.Tensor]:
    """The function for CPU tensors (and, for v2, method "default"), the original otherwise."""
    ours = multi_scale_deformable_attention_v2 if name.endswith("_v2") else multi_scale_deformable_attention

    @functools.wraps(original)
    def dispatch(value, value_spatial_shapes, sampling_locations, attention_weights, *args, **kwargs):
        method = args[1] if len(args) > 1 else kwargs.get("method", "default")
        if method == "default" and _on_cpu(value, sampling_locations, attention_weights):
            return ours(value, value_spatial_shapes, sampling_locations, attention_weights, *args, **kwargs)
        return original(value, value_spatial_shapes, sampling_locations, attention_weights, *args, **kwargs)

    dispatch.__detr3d_original__ = original
    return dispatch


# Module-level functions are shared by every model of a family: patched once, restored when the last handle
# that needed them is removed (in any order).
_LOCK = threading.Lock()
_SHARED: dict[tuple[str, str], list] = {}  # (module, name) -> [original, dispatcher, handles]


def _is_layer(module: object) -> bool:
    cls = type(module)
    if isinstance(module, _CpuLayer) or not cls.__module__.startswith("transformers."):
        return False
    return getattr(cls, "kernel_layer_name", None) == LAYER_NAME or cls.__name__ == LAYER_NAME


def _is_original_function(f: object, name: str) -> bool:
    return (
        callable(f)
        and getattr(f, "__name__", None) == name
        and getattr(f, "__module__", "").startswith("transformers.")
        and not hasattr(f, "__detr3d_original__")
    )


class TransformersPatch:
    """What `use_in_transformers` changed in one model; `remove()` (or leaving a `with` block) restores it.

    Attributes (names as in `model.named_modules()`, for inspection):
        layers: the submodules replaced by the op's layer.
        attributes: the modules whose `ms_deformable_attn_core` (d_fine, deimv2) now dispatches to the op.
        functions: the "module.function" globals (rt_detr_v2, mask2former, oneformer) that dispatch to it.
    """

    def __init__(self) -> None:
        self._layers: list[tuple[nn.Module, str, nn.Module, _CpuLayer]] = []
        self._attributes: list[tuple[nn.Module, object, object]] = []
        self._functions: list[tuple[str, str]] = []
        self.layers: list[str] = []
        self.attributes: list[str] = []
        self.functions: list[str] = []
        self.removed = False

    def remove(self) -> None:
        """Put back every original layer object, attribute and function (a second call does nothing). A layer or
        attribute that something else replaced meanwhile is left as it is."""
        if self.removed:
            return
        self.removed = True
        for parent, name, original, ours in reversed(self._layers):
            if parent._modules.get(name) is ours:
                setattr(parent, name, original)
        for module, original, ours in reversed(self._attributes):
            if module.__dict__.get(_INSTANCE_ATTRIBUTE) is ours:
                module.__dict__[_INSTANCE_ATTRIBUTE] = original
        with _LOCK:
            for key in self._functions:
                entry = _SHARED[key]
                entry[2] -= 1
                if entry[2] == 0:
                    del _SHARED[key]
                    module = sys.modules.get(key[0])
                    if module is not None and getattr(module, key[1], None) is entry[1]:
                        setattr(module, key[1], entry[0])

    def __enter__(self) -> TransformersPatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()

    def __repr__(self) -> str:
        state = "removed" if self.removed else "active"
        return (
            f"TransformersPatch({state}: {len(self.layers)} layers, {len(self.attributes)} attributes, "
            f"functions {self.functions})"
        )


def use_in_transformers(model: nn.Module) -> TransformersPatch:
    """Make a `transformers` model compute its multi-scale deformable attention with the fused op on the CPU.

    * Every `MultiScaleDeformableAttention` submodule (the hub-kernel layer) is replaced by a layer that runs the
      op for CPU tensors and calls the original module otherwise. The layers hold no parameters or buffers, so
      `state_dict()` is unchanged; the new layer is not one `kernels` maps, so transformers' re-kernelization
      (`train()` / `eval()` of a model loaded with `use_kernels`) leaves it in place.
    * Every `ms_deformable_attn_core` attribute (d_fine, deimv2) and the module-level
      `multi_scale_deformable_attention` / `_v2` of the model's modeling modules (mask2former, oneformer,
      rt_detr_v2) dispatch to this module's functions for CPU tensors (and method "default"). Module-level
      functions are shared by every model of the family in the process while a handle needs them.

    Returns a handle; `handle.remove()` restores the original objects (also `with use_in_transformers(m): ...`).
    Raises ValueError when the model contains no multi-scale deformable attention of either form.
    """
    if not isinstance(model, nn.Module):
        raise TypeError(
            f"model: expected a torch.nn.Module (a transformers model), got {type(model).__name__}"
        )
    patch = TransformersPatch()
    names = {id(m): n for n, m in model.named_modules(remove_duplicate=False)}
    modules = list(model.modules())
    for parent in modules:
        for name, child in list(parent._modules.items()):
            if child is not None and _is_layer(child):
                ours = _CpuLayer(child)
                setattr(parent, name, ours)
                patch._layers.append((parent, name, child, ours))
                prefix = names.get(id(parent), "")
                patch.layers.append(f"{prefix}.{name}" if prefix else name)
    captured: set[str] = set()
    for module in modules:
        core = module.__dict__.get(_INSTANCE_ATTRIBUTE)
        if _is_original_function(core, _FUNCTION_NAMES[1]):
            ours = _dispatcher(core, _FUNCTION_NAMES[1])
            module.__dict__[_INSTANCE_ATTRIBUTE] = ours
            patch._attributes.append((module, core, ours))
            patch.attributes.append(names.get(id(module), ""))
            captured.add(core.__module__)
    for module_name in sorted({type(m).__module__ for m in modules} - captured):
        if module_name.startswith("transformers.models."):
            _patch_functions(patch, sys.modules.get(module_name))
    if not (patch.layers or patch.attributes or patch.functions):
        raise ValueError(
            f"model: found no multi-scale deformable attention in this {type(model).__name__} (no "
            f"transformers {LAYER_NAME} submodule, {_INSTANCE_ATTRIBUTE} attribute or modeling-module "
            f"function {' / '.join(_FUNCTION_NAMES)})"
        )
    return patch


def _patch_functions(patch: TransformersPatch, module: ModuleType | None) -> None:
    if module is None:
        return
    with _LOCK:
        for name in _FUNCTION_NAMES:
            key = (module.__name__, name)
            current = module.__dict__.get(name)
            if key in _SHARED and current is _SHARED[key][1]:
                _SHARED[key][2] += 1
            elif _is_original_function(current, name) and current.__module__ == module.__name__:
                dispatcher = _dispatcher(current, name)
                _SHARED[key] = [current, dispatcher, 1]
                setattr(module, name, dispatcher)
            else:
                continue
            patch._functions.append(key)
            patch.functions.append(f"{module.__name__}.{name}")


# --- the kernels library's route -------------------------------------------------------------------------------


class KernelsLayerRepository:
    """A repository for the `kernels` library's mapping (its protocol: `load()` returns the layer class) that
    serves `MultiScaleDeformableAttention` from this package, with nothing to download."""

    layer_name = LAYER_NAME

    def load(self) -> type[nn.Module]:
        return MultiScaleDeformableAttention

    def __eq__(self, other: object) -> bool:
        return isinstance(other, KernelsLayerRepository)

    def __hash__(self) -> int:
        return hash(KernelsLayerRepository)

    def __str__(self) -> str:
        return f"detr3d_ops.msda.transformers, layer `{LAYER_NAME}`"


def kernels_mapping() -> dict[str, dict[str, KernelsLayerRepository]]:
    """`{"MultiScaleDeformableAttention": {"cpu": KernelsLayerRepository()}}`, for `kernels.register_kernel_mapping`
    or `kernels.use_kernel_mapping`: with it, transformers' kernelization (`from_pretrained`'s default
    `use_kernels`, `model.set_use_kernels(True)`) gives the layers of a CPU model this package's forward."""
    return {LAYER_NAME: {"cpu": KernelsLayerRepository()}}
