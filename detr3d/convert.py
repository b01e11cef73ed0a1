"""Convert the published DETR3D checkpoints (WangYueFt/detr3d, mmdet3d plugin) into this project's model.

Source layout (``Detr3D`` = mmdet3d ``MVXTwoStageDetector`` with ``img_backbone``, ``img_neck``,
``pts_bbox_head``; mmcv ``BaseTransformerLayer`` / ``MultiheadAttention`` / ``FFN`` naming), for decoder layer
``N`` and prediction branch ``i``::

    img_backbone.<mmdet ResNet / DD3D VoVNet names>    -> backbone.<same>   (incl. DCNv2 conv2.conv_offset.*)
    img_neck.lateral_convs.{i}.conv.{weight,bias}      -> neck.lateral_convs.{i}.{weight,bias}
    img_neck.fpn_convs.{i}.conv.{weight,bias}          -> neck.fpn_convs.{i}.{weight,bias}
    pts_bbox_head.query_embedding.weight   (Q, 2C)     -> head.query_embedding.weight   (first C: query_pos)
    pts_bbox_head.transformer.reference_points.*       -> head.reference_points.*
    pts_bbox_head.transformer.decoder.layers.{N}.
        attentions.0.attn.in_proj_weight / in_proj_bias        -> head.layers.{N}.self_attn.<same>
        attentions.0.attn.out_proj.{weight,bias}               -> head.layers.{N}.self_attn.out_proj.*
        attentions.1.attention_weights.*  (cams*levels*points) -> head.layers.{N}.cross_attn.attention_weights.*
        attentions.1.output_proj.*                             -> head.layers.{N}.cross_attn.output_proj.*
        attentions.1.position_encoder.{0,1,3,4}.*              -> head.layers.{N}.cross_attn.position_encoder.<same>
        norms.{0,1,2}.*                                        -> head.layers.{N}.norm{1,2,3}.*
        ffns.0.layers.0.0.*  (Linear C -> F)                   -> head.layers.{N}.ffn.0.*
        ffns.0.layers.1.*    (Linear F -> C)                   -> head.layers.{N}.ffn.3.*
    pts_bbox_head.cls_branches.{i}.{0,1,3,4,6}.*       -> head.cls_branches.{i}.<same>  (last layer: rows permuted)
    pts_bbox_head.reg_branches.{i}.{0,2,4}.*           -> head.reg_branches.{i}.<same>  (last layer: box convention)
    pts_bbox_head.code_weights  (10,)                  -> ignored (a loss weight, not part of the network)

Class order: the published configs train with ``class_names = [car, truck, construction_vehicle, bus,
trailer, barrier, motorcycle, bicycle, pedestrian, traffic_cone]`` (`ORIGINAL_CLASSES`), not this project's
`detr3d.classes.CLASSES`; the rows of every last classification layer are permuted accordingly (a checkpoint's
``meta["CLASSES"]``, when present, wins).

Box convention (derivation). The box code is ``normalize_bbox(gt)`` =
``(cx, cy, log t[3], log t[4], cz, log t[5], sin t[6], cos t[6], vx, vy)`` of the LiDAR box tensor ``t``.

- mmdet3d < 1.0 (v0.17, the published checkpoints): the nuScenes converter stores ``t[3:6] = Box.wlh =
  (w, l, h)`` and ``t[6] = -yaw - pi/2``, ``yaw`` the lidar-frame heading from +x (``Box.orientation
  .yaw_pitch_roll[0]``); its result writer undoes it (``box_yaw = -yaw - pi/2``, ``wlh = dims``).
- mmdet3d >= 1.0: ``t[3:6] = (l, w, h)`` and ``t[6] = yaw`` (the upstream repo converts old predictions
  for 1.x with ``t[..., [3, 4]] = t[..., [4, 3]]; t[..., 6] = -t[..., 6] - pi / 2``).
- This project: ``(cx, cy, log w, log l, cz, log h, sin yaw, cos yaw, vx, vy)``: the sizes in v0.17's
  order (w across the heading, l along it) and the yaw in v1.0's meaning.

So for a v0.17 checkpoint the size rows stay and only the yaw changes: with ``y_old = -yaw - pi/2``,
``sin yaw = sin(-y_old - pi/2) = -cos y_old`` and ``cos yaw = cos(-y_old - pi/2) = -sin y_old`` (the map is
an involution), i.e. new row 6 = -(old row 7), new row 7 = -(old row 6), weights and biases alike; this is
linear, hence exact for every input. For a v1.0 checkpoint the log-size rows 2 and 3 are swapped and the
yaw rows stay. Centre rows (0, 1, 4) and velocity rows (8, 9) are untouched in both cases: the LiDAR frame
itself did not change between the versions (x right / y forward / z up of the LIDAR_TOP sensor), only the
box parametrisation, and velocity was always the global velocity rotated into that frame (not relative to
the heading), so predicted velocities keep their meaning.

Backbones: ResNet-18/34/50/101 (mmdet's names are torchvision's), with DCNv2 (`detr3d.models.dcn`) in
every stage whose ``conv2`` has a ``conv_offset`` (the R101: layer3 and layer4), and DD3D's VoVNetV2-99-eSE
(`detr3d.models.vovnet`, recognised by its ``stem.stem_1/conv.weight``). The inferred model config records
the normalisation the weights expect: "caffe" for caffe-style ResNets, "pytorch" for pytorch-style ones,
"dd3d" for the VoVNet. Any key that has no mapping is an error.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from detr3d.classes import CLASSES
from detr3d.config import ModelConfig
from detr3d.models.state import head_sizes, model_shapes, non_finite_problem, shape_problems
from detr3d.training.checkpoint import CHECKPOINT_FORMAT, RefusedCheckpointError, read_torch_file

__all__ = [
    "BOX_CONVENTIONS",
    "ORIGINAL_CLASSES",
    "ConversionError",
    "ConversionReport",
    "convert_box_code_rows",
    "convert_checkpoint",
    "convert_checkpoint_file",
    "read_source_checkpoint",
]

#: The label order of the published DETR3D configs (``class_names`` in detr3d_res101_gridmask.py).
ORIGINAL_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)

#: Box conventions of source checkpoints: mmdet3d < 1.0 (the published ones), >= 1.0, or already ours.
BOX_CONVENTIONS: tuple[str, ...] = ("mmdet3d-v0.17", "mmdet3d-v1.0", "detr3d")

_IGNORED = {"pts_bbox_head.code_weights": "loss weights of the box code (not part of the network)"}

# (source pattern, target template) in order; the first match wins.
_RULES: tuple[tuple[re.Pattern[str], str], ...] = tuple(
    (re.compile(p), t)
    for p, t in (
        (r"^img_backbone\.(.+)$", r"backbone.\1"),
        (r"^img_neck\.(lateral_convs|fpn_convs)\.(\d+)\.conv\.(weight|bias)$", r"neck.\1.\2.\3"),
        (r"^pts_bbox_head\.query_embedding\.weight$", "head.query_embedding.weight"),
        (r"^pts_bbox_head\.transformer\.reference_points\.(weight|bias)$", r"head.reference_points.\1"),
        (
            r"^pts_bbox_head\.transformer\.decoder\.layers\.(\d+)\.attentions\.0\.attn\."
            r"(in_proj_weight|in_proj_bias|out_proj\.weight|out_proj\.bias)$",
            r"head.layers.\1.self_attn.\2",
        ),
        (
            r"^pts_bbox_head\.transformer\.decoder\.layers\.(\d+)\.attentions\.1\."
            r"(attention_weights|output_proj)\.(weight|bias)$",
            r"head.layers.\1.cross_attn.\2.\3",
        ),
        (
            r"^pts_bbox_head\.transformer\.decoder\.layers\.(\d+)\.attentions\.1\.position_encoder\."
            r"([0134])\.(weight|bias)$",
            r"head.layers.\1.cross_attn.position_encoder.\2.\3",
        ),
        (
            r"^pts_bbox_head\.transformer\.decoder\.layers\.(\d+)\.norms\.0\.(weight|bias)$",
            r"head.layers.\1.norm1.\2",
        ),
        (
            r"^pts_bbox_head\.transformer\.decoder\.layers\.(\d+)\.norms\.1\.(weight|bias)$",
            r"head.layers.\1.norm2.\2",
        ),
        (
            r"^pts_bbox_head\.transformer\.decoder\.layers\.(\d+)\.norms\.2\.(weight|bias)$",
            r"head.layers.\1.norm3.\2",
        ),
        (
            r"^pts_bbox_head\.transformer\.decoder\.layers\.(\d+)\.ffns\.0\.layers\.0\.0\.(weight|bias)$",
            r"head.layers.\1.ffn.0.\2",
        ),
        (
            r"^pts_bbox_head\.transformer\.decoder\.layers\.(\d+)\.ffns\.0\.layers\.1\.(weight|bias)$",
            r"head.layers.\1.ffn.3.\2",
        ),
        (r"^pts_bbox_head\.cls_branches\.(\d+)\.([01346])\.(weight|bias)$", r"head.cls_branches.\1.\2.\3"),
        (r"^pts_bbox_head\.reg_branches\.(\d+)\.([024])\.(weight|bias)$", r"head.reg_branches.\1.\2.\3"),
    )
)
_CLS_LAST = re.compile(r"^head\.cls_branches\.\d+\.6\.(weight|bias)$")
_REG_LAST = re.compile(r"^head\.reg_branches\.\d+\.4\.(weight|bias)$")
_BLOCKS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}


class ConversionError(ValueError):
    """The state dict has keys or shapes this converter cannot map; the message lists them."""


@dataclass
class ConversionReport:
    """What `convert_checkpoint` did.

    ``mapped`` source -> target key; ``not_mapped`` source keys deliberately left out (DCN offsets) with the
    reason; ``ignored`` non-network source keys; ``class_order`` the source label order; ``box_convention``;
    ``model_config`` the `detr3d.config.ModelConfig` values inferred from the shapes; ``equivalent`` whether
    the converted network computes what the source did (False when DCN offsets were dropped).
    """

    mapped: dict[str, str] = field(default_factory=dict)
    not_mapped: dict[str, str] = field(default_factory=dict)
    ignored: dict[str, str] = field(default_factory=dict)
    class_order: tuple[str, ...] = ORIGINAL_CLASSES
    box_convention: str = "mmdet3d-v0.17"
    model_config: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def equivalent(self) -> bool:
        return not self.not_mapped

    def summary(self) -> str:
        """A few human-readable lines."""
        lines = [
            f"mapped {len(self.mapped)} tensors; box convention {self.box_convention}; "
            f"class order {list(self.class_order)} -> {list(CLASSES)}",
            f"model: {self.model_config}",
        ]
        if self.ignored:
            lines.append(f"ignored (not network weights): {sorted(self.ignored)}")
        if self.not_mapped:
            lines.append(
                f"NOT mapped: {len(self.not_mapped)} keys, e.g. {sorted(self.not_mapped)[0]}; the converted "
                "model is NOT equivalent to the source"
            )
        lines.extend(self.notes)
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {
            "mapped": dict(self.mapped),
            "not_mapped": dict(self.not_mapped),
            "ignored": dict(self.ignored),
            "class_order": list(self.class_order),
            "box_convention": self.box_convention,
            "model_config": dict(self.model_config),
            "equivalent": self.equivalent,
            "notes": list(self.notes),
        }


def convert_box_code_rows(tensor: torch.Tensor, box_convention: str) -> torch.Tensor:
    """Rows of a last regression layer (weight (10, C) or bias (10,)) from ``box_convention`` to ours.

    "mmdet3d-v0.17": rows 6, 7 (sin, cos of ``-yaw - pi/2``) -> (-row 7, -row 6); "mmdet3d-v1.0": rows 2, 3
    (log l, log w) swapped; "detr3d": unchanged. Rows beyond 7 (velocity) and the centre rows never change.
    """
    if box_convention not in BOX_CONVENTIONS:
        raise ValueError(f"box_convention: expected one of {BOX_CONVENTIONS}, got {box_convention!r}")
    if tensor.shape[0] < 8:
        raise ConversionError(f"regression layer: expected >= 8 output rows, got shape {tuple(tensor.shape)}")
    out = tensor.clone()
    if box_convention == "mmdet3d-v0.17":
        out[6], out[7] = -tensor[7], -tensor[6]
    elif box_convention == "mmdet3d-v1.0":
        out[2], out[3] = tensor[3], tensor[2]
    return out


def _unwrap(checkpoint: Mapping[str, Any]) -> tuple[Mapping[str, Any], Sequence[str] | None]:
    """(state dict, class names from meta) of a bare state dict or an mmcv checkpoint."""
    classes = None
    state = checkpoint
    if "state_dict" in checkpoint and isinstance(checkpoint["state_dict"], Mapping):
        meta = checkpoint.get("meta")
        if isinstance(meta, Mapping) and meta.get("CLASSES") is not None:
            classes = list(meta["CLASSES"])
        state = checkpoint["state_dict"]
    if state and all(k.startswith("module.") for k in state):  # (Distributed)DataParallel prefix
        state = {k[len("module.") :]: v for k, v in state.items()}
    return state, classes


def _infer_depth(state: Mapping[str, Any]) -> int:
    counts = []
    for stage in range(1, 5):
        blocks = {int(m.group(1)) for k in state if (m := re.match(rf"^backbone\.layer{stage}\.(\d+)\.", k))}
        counts.append(len(blocks))
    bottleneck = any(re.match(r"^backbone\.layer1\.0\.conv3\.weight$", k) for k in state)
    for depth, blocks in _BLOCKS.items():
        if tuple(counts) == blocks and bottleneck == (depth >= 50):
            return depth
    raise ConversionError(
        f"backbone: blocks per stage {tuple(counts)} ({'bottleneck' if bottleneck else 'basic'}) match no "
        "ResNet-18/34/50/101, and it is not the VoVNet-99 (no backbone.stem.stem_1/conv.weight)"
    )


def _infer_backbone(state: Mapping[str, Any], style: str | None) -> dict[str, Any]:
    """The backbone part of the model config: VoVNet-99 (DD3D's, as the published VoVNet model's config:
    BatchNorm in eval mode, stem and stage2 frozen) or a ResNet with DCNv2 where the keys have offsets."""
    if "backbone.stem.stem_1/conv.weight" in state:
        return {
            "backbone": "vovnet",
            "frozen_stages": 1,
            "norm": "batch",
            "norm_eval": True,
            "normalization": "dd3d",
        }
    depth = _infer_depth(state)
    if style is None:
        style = "caffe" if depth == 101 else "pytorch"
    dcn = tuple(
        any(re.match(rf"^backbone\.layer{stage}\.\d+\.conv2\.conv_offset\.weight$", k) for k in state)
        for stage in range(1, 5)
    )
    return {
        "backbone": "resnet",
        "depth": depth,
        "stage_with_dcn": dcn,
        "frozen_stages": 1,
        "norm": "frozen",
        "norm_eval": True,
        "style": style,
        "normalization": "caffe" if style == "caffe" else "pytorch",
    }


def _infer_config(state: Mapping[str, torch.Tensor], style: str | None) -> dict[str, Any]:
    try:
        sizes = head_sizes(state)
        attn_w = state["head.layers.0.cross_attn.attention_weights.weight"]
        ffn = state["head.layers.0.ffn.0.weight"]
    except KeyError as err:
        raise ConversionError(
            f"head: missing {err.args[0]!r} after renaming; not a DETR3D checkpoint?"
        ) from err
    num_cams, num_levels = 6, 4
    if attn_w.shape[0] % (num_cams * num_levels):
        raise ConversionError(
            f"attention_weights: {attn_w.shape[0]} rows are not 6 cameras x 4 levels x points"
        )
    config = {**_infer_backbone(state, style), **sizes}
    num_points = int(attn_w.shape[0]) // (num_cams * num_levels)
    if num_points != 1:
        raise ConversionError(f"cross-attention: {num_points} points per query; the original uses 1")
    if int(ffn.shape[0]) != 512:
        raise ConversionError(f"ffn: hidden width {int(ffn.shape[0])}; the decoder uses 512")
    return config


def _check_against_model(state: dict[str, torch.Tensor], config: dict[str, Any]) -> None:
    """Every key and shape of ``build_model(config)`` present, nothing else (`detr3d.models.state`: no model
    is built). ``num_batches_tracked`` counters are dropped when the model (FrozenBatchNorm2d) has none."""
    reference = model_shapes(ModelConfig(**config))
    for key in [k for k in state if k.endswith("num_batches_tracked") and k not in reference]:
        del state[key]
    problems = shape_problems(state, ModelConfig(**config))
    if problems:
        raise ConversionError(
            f"the converted weights do not fit build_model({config}): " + "; ".join(problems)
        )


def convert_checkpoint(
    state_dict: Mapping[str, Any],
    *,
    box_convention: str = "mmdet3d-v0.17",
    class_names: Sequence[str] | None = None,
    style: str | None = None,
) -> tuple[dict[str, torch.Tensor], ConversionReport]:
    """Rename and transform a published DETR3D state dict for `detr3d.models.detector.Detr3D`.

    ``state_dict``: the source state dict (or an mmcv checkpoint with ``state_dict`` / ``meta``; a
    ``module.`` prefix on every key is stripped). ``box_convention``: see the module doc (default: the
    published mmdet3d v0.17 checkpoints). ``class_names``: the source label order (default: the checkpoint's
    ``meta["CLASSES"]``, else `ORIGINAL_CLASSES`). ``style``: the backbone style to record in the inferred
    model config (default: "caffe" for ResNet-101, as the published R101, else "pytorch").

    Returns ``(new_state_dict, report)``; ``new_state_dict`` loads with ``strict=True`` into
    ``build_model(report.model_config)``. Raises `ConversionError` listing every unmappable key.
    """
    if box_convention not in BOX_CONVENTIONS:
        raise ValueError(f"box_convention: expected one of {BOX_CONVENTIONS}, got {box_convention!r}")
    if not isinstance(state_dict, Mapping):
        raise ConversionError(f"state_dict: expected a dict of tensors, got {type(state_dict).__name__}")
    state, meta_classes = _unwrap(state_dict)
    source_classes = tuple(class_names if class_names is not None else (meta_classes or ORIGINAL_CLASSES))
    if sorted(source_classes) != sorted(CLASSES):
        raise ConversionError(f"class_names: expected a permutation of {CLASSES}, got {list(source_classes)}")
    report = ConversionReport(class_order=source_classes, box_convention=box_convention)
    out: dict[str, torch.Tensor] = {}
    unknown = []
    for key, value in state.items():
        if key in _IGNORED:
            report.ignored[key] = _IGNORED[key]
            continue
        for pattern, template in _RULES:
            if pattern.match(key):
                target = pattern.sub(template, key)
                break
        else:
            unknown.append(key)
            continue
        if not isinstance(value, torch.Tensor):
            raise ConversionError(f"{key}: expected a tensor, got {type(value).__name__}")
        if target in out:
            raise ConversionError(f"{key}: maps onto {target!r}, which another key already filled")
        report.mapped[key] = target
        out[target] = value.detach().clone()
    if unknown:
        raise ConversionError(
            f"{len(unknown)} keys have no mapping (refusing to drop them silently): {sorted(unknown)[:20]}"
            + (" ..." if len(unknown) > 20 else "")
        )
    non_finite = non_finite_problem({key: state[key] for key in report.mapped})
    if non_finite:
        raise ConversionError(f"refusing to convert: {non_finite}")
    permutation = [source_classes.index(name) for name in CLASSES]
    for key in list(out):
        if _CLS_LAST.match(key):
            if out[key].shape[0] != len(CLASSES):
                raise ConversionError(
                    f"{key}: expected {len(CLASSES)} class rows, got {tuple(out[key].shape)}"
                )
            out[key] = out[key][permutation].clone()
        elif _REG_LAST.match(key):
            out[key] = convert_box_code_rows(out[key], box_convention)
    report.model_config = _infer_config(out, style)
    try:
        ModelConfig(**report.model_config)
    except ValueError as err:  # e.g. deformable convs in a ResNet-18's basic blocks
        raise ConversionError(f"the source network has no detr3d equivalent: {err}") from err
    _check_against_model(out, report.model_config)

    return out, report


def read_source_checkpoint(path: str | os.PathLike, *, unsafe_load: bool = False) -> Mapping[str, Any]:
    """The checkpoint to convert, read with ``weights_only=True`` (`read_torch_file`) unless ``unsafe_load``
    (which can run code embedded in the file: only for files from a source you trust). Errors name the
    file: unreadable or refused (`detr3d.training.checkpoint.CheckpointError`), not a dict, or already a
    detr3d checkpoint (`ConversionError`)."""
    try:
        source = read_torch_file(path, weights_only=not unsafe_load)
    except RefusedCheckpointError as err:
        raise RefusedCheckpointError(
            f"{err}; if you trust the file: unsafe_load=True (detr3d convert-checkpoint --unsafe-load)"
        ) from err
    label = f"checkpoint {str(path)!r}"
    if not isinstance(source, Mapping):
        raise ConversionError(
            f"{label}: holds a {type(source).__name__}; expected a state dict or an mmcv checkpoint "
            "{'state_dict': ..., 'meta': ...}"
        )
    if source.get("format") == CHECKPOINT_FORMAT:
        raise ConversionError(f"{label}: already a detr3d checkpoint; use it as it is (--checkpoint)")
    return source


def convert_checkpoint_file(
    path: str | os.PathLike, *, unsafe_load: bool = False, **options: Any
) -> tuple[dict[str, torch.Tensor], ConversionReport]:
    """`convert_checkpoint` (with ``options``) of the file ``path`` (`read_source_checkpoint`); a
    `ConversionError` names the file."""
    source = read_source_checkpoint(path, unsafe_load=unsafe_load)
    try:
        return convert_checkpoint(source, **options)
    except ConversionError as err:
        raise ConversionError(f"checkpoint {str(path)!r}: {err}") from err
