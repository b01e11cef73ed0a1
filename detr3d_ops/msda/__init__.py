"""Multi-scale deformable attention (Deformable DETR, eq. 3; BEVFormer, DINO, ...) as a fused CPU op.

`multi_scale_deformable_attention` is the op (also `detr3d_ops.multi_scale_deformable_attention`);
`reference` holds the pure-PyTorch paths (mmcv's, the oracle and baseline; and the kernel's rule, which runs
off the CPU). The mmcv / BEVFormer drop-ins (`detr3d_ops.msda.mmcv`) are importable from here:

    from detr3d_ops.msda import multi_scale_deformable_attn_pytorch   # instead of mmcv.ops.multi_scale_deform_attn's

and the transformers ones (`detr3d_ops.msda.transformers`, which never imports transformers itself):

    handle = detr3d_ops.msda.use_in_transformers(model)   # a transformers model now runs the op on the CPU
    handle.remove()                                        # and is back to the original
"""

from __future__ import annotations

from detr3d_ops.msda import reference
from detr3d_ops.msda.mmcv import (
    MultiScaleDeformableAttnFunction,
    MultiScaleDeformableAttnFunction_fp16,
    MultiScaleDeformableAttnFunction_fp32,
    multi_scale_deformable_attn_pytorch,
)
from detr3d_ops.msda.op import multi_scale_deformable_attention
from detr3d_ops.msda.transformers import (
    MultiScaleDeformableAttention,
    TransformersPatch,
    multi_scale_deformable_attention_v2,
    use_in_transformers,
)

__all__ = [
    "MultiScaleDeformableAttention",
    "MultiScaleDeformableAttnFunction",
    "MultiScaleDeformableAttnFunction_fp16",
    "MultiScaleDeformableAttnFunction_fp32",
    "multi_scale_deformable_attention",
    "multi_scale_deformable_attn_pytorch",
    "multi_scale_deformable_attention_v2",
    "reference",
    "TransformersPatch",
    "use_in_transformers",
]
