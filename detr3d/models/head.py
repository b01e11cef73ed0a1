"""The DETR3D detection head: learned object queries refined by six decoder layers of self-attention,
3D-to-2D cross-attention (the fused `detr3d_ops.feature_sampling`) and an FFN, with per-layer class and box
branches and iterative reference-point refinement (the original ``with_box_refine=True`` configuration).

Operation order and initialisation follow the original Detr3DTransformer / Detr3DTransformerDecoder /
Detr3DCrossAtten / Detr3DHead. One addition, off in the paper configurations: proposal queries (``num_proposals``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

import detr3d_ops
from detr3d.boxes import CODE_DIM, PC_RANGE, range_to_metres
from detr3d_ops._messages import shown

__all__ = ["DecoderLayer", "Detr3DCrossAttention", "Detr3DHead", "Sampler", "inverse_sigmoid"]

#: The sampling op's signature: (feats, reference_points, lidar2img, image_size, pc_range=, weights=)
#: -> (out (B, Q, C), mask (B, Q, N, P)); `detr3d_ops.feature_sampling` or its `reference` twin.
Sampler = Callable[..., tuple[Tensor, Tensor]]

#: The classification prior of the original (mmcv ``bias_init_with_prob(0.01)``): sigmoid(bias) = 0.01.
CLS_PRIOR_PROB = 0.01


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    """log(x / (1 - x)) with x clamped to [0, 1] and both terms to >= eps (finite for any input); any shape."""
    x = x.clamp(min=0.0, max=1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))


def _check_pc_range(pc_range: Sequence[float]) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in pc_range)
    except (TypeError, ValueError, OverflowError):  # not numbers, or an int beyond the float range
        values = ()
    finite = len(values) == 6 and all(math.isfinite(v) for v in values)
    if not (finite and all(values[i] < values[i + 3] for i in range(3))):
        raise ValueError(
            "pc_range: expected (x_min, y_min, z_min, x_max, y_max, z_max), finite, min < max, "
            f"got {shown(pc_range)}"
        )
    return values


class Detr3DCrossAttention(nn.Module):
    """3D-to-2D cross-attention (the original Detr3DCrossAtten): sample every camera and FPN level at the
    projection of each query's reference point, weight the samples, project, add the residual and an
    encoding of the reference point.

    ``out = dropout(output_proj(sum_{n,p,l} w_{q,n,p,l} * valid * f_l(proj_n(ref_p)))) + query
    + position_encoder(inverse_sigmoid(ref))`` with ``w = sigmoid(Linear(query + query_pos))``.

    """

    def __init__(
        self,
        embed_dims: int = 256,
        num_cams: int = 6,
        num_levels: int = 4,
        dropout: float = 0.1,
        pc_range: Sequence[float] = PC_RANGE,
        sampler: Sampler | None = None,
    ) -> None:
        super().__init__()
        for name, value in (("embed_dims", embed_dims), ("num_cams", num_cams), ("num_levels", num_levels)):
            if value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        self.embed_dims = embed_dims
        self.num_cams = num_cams
        self.num_levels = num_levels
        self.pc_range = _check_pc_range(pc_range)
        self.sampler: Sampler = detr3d_ops.feature_sampling if sampler is None else sampler
        self.attention_weights = nn.Linear(embed_dims, num_cams * num_levels)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.dropout = nn.Dropout(dropout)
        self.position_encoder = nn.Sequential(
            nn.Linear(3, embed_dims),
            nn.LayerNorm(embed_dims),
            nn.ReLU(inplace=True),
            nn.Linear(embed_dims, embed_dims),
            nn.LayerNorm(embed_dims),
            nn.ReLU(inplace=True),
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The original init_weight: attention weights 0 (so sigmoid gives 0.5), output_proj xavier, bias 0."""
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor,
        feats: Sequence[Tensor],
        reference_points: Tensor,
        lidar2img: Tensor,
        image_size: Sequence[float],
    ) -> Tensor:
        """query, query_pos (B, Q, C); feats L x (B, N, C, H_l, W_l); reference_points (B, Q, 3) in [0, 1];
        lidar2img (B, N, 4, 4); image_size (H, W) of the padded image -> (B, Q, C)."""
        B, Q, _ = query.shape
        q = query + query_pos
        weights = self.attention_weights(q).view(B, Q, self.num_cams, 1, self.num_levels)
        sampled, _ = self.sampler(
            feats,
            reference_points,
            lidar2img,
            image_size,
            pc_range=self.pc_range,
            weights=weights.sigmoid(),
        )
        pos = self.position_encoder(inverse_sigmoid(reference_points))
        return self.dropout(self.output_proj(sampled)) + query + pos


class DecoderLayer(nn.Module):
    """One decoder layer in the original order: self_attn, norm, cross_attn, norm, ffn, norm.

    Self-attention as mmcv's MultiheadAttention with ``dropout=0.1``: 0.1 dropout on the attention
    probabilities and on the output before the residual; query = key = content + pos, value = content.
    The cross-attention adds its own residual. FFN: Linear, ReLU, dropout, Linear, dropout, residual.
    """

    def __init__(
        self,
        cross_attn: Detr3DCrossAttention,
        num_heads: int = 8,
        feedforward_dims: int = 512,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        embed_dims = cross_attn.embed_dims
        if embed_dims % num_heads != 0:
            raise ValueError(f"num_heads: must divide embed_dims={embed_dims}, got {num_heads}")
        self.self_attn = nn.MultiheadAttention(embed_dims, num_heads, dropout=dropout, batch_first=True)
        self.self_attn_drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(embed_dims)
        self.cross_attn = cross_attn
        self.norm2 = nn.LayerNorm(embed_dims)
        self.ffn = nn.Sequential(
            nn.Linear(embed_dims, feedforward_dims),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(feedforward_dims, embed_dims),
            nn.Dropout(dropout),
        )
        self.norm3 = nn.LayerNorm(embed_dims)

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor,
        feats: Sequence[Tensor],
        reference_points: Tensor,
        lidar2img: Tensor,
        image_size: Sequence[float],
    ) -> Tensor:
        """query, query_pos (B, Q, C); reference_points (B, Q, 3) in [0, 1] -> updated query (B, Q, C)."""
        qk = query + query_pos
        attn, _ = self.self_attn(qk, qk, query, need_weights=False)
        query = self.norm1(query + self.self_attn_drop(attn))
        query = self.norm2(self.cross_attn(query, query_pos, feats, reference_points, lidar2img, image_size))
        return self.norm3(query + self.ffn(query))


def _cls_branch(embed_dims: int, num_classes: int) -> nn.Sequential:
    """[Linear, LayerNorm, ReLU] x 2, Linear -> num_classes; last bias at the 0.01 prior."""
    branch = nn.Sequential(
        nn.Linear(embed_dims, embed_dims),
        nn.LayerNorm(embed_dims),
        nn.ReLU(inplace=True),
        nn.Linear(embed_dims, embed_dims),
        nn.LayerNorm(embed_dims),
        nn.ReLU(inplace=True),
        nn.Linear(embed_dims, num_classes),
    )
    nn.init.constant_(branch[-1].bias, -math.log((1 - CLS_PRIOR_PROB) / CLS_PRIOR_PROB))
    return branch


def _reg_branch(embed_dims: int, code_size: int) -> nn.Sequential:
    """[Linear, ReLU] x 2, Linear -> code_size (PyTorch default init, as the original)."""
    return nn.Sequential(
        nn.Linear(embed_dims, embed_dims),
        nn.ReLU(),
        nn.Linear(embed_dims, embed_dims),
        nn.ReLU(),
        nn.Linear(embed_dims, code_size),
    )


class Detr3DHead(nn.Module):
    """Object queries -> per-layer class logits and box codes, with iterative reference-point refinement.

    Layer i samples at ref_i (ref_0 = sigmoid(Linear(query_pos)), the learned priors) and predicts
    ``centre_i = sigmoid((reg_i[0:2], reg_i[4:5]) + inverse_sigmoid(ref_i))``, reported in metres in the
    box code; ``ref_{i+1} = centre_i.detach()``. As in the original, the refinement uses the same regression
    output as the box (the original calls the branch twice on the same input; the decoder's call is
    detached, so one call gives identical values and gradients). Box code layout: (cx, cy, log w, log l,
    cz, log h, sin, cos, vx, vy), entries other than the centre as regressed.

    """

    def __init__(
        self,
        num_classes: int = 10,
        num_queries: int = 900,
        embed_dims: int = 256,
        num_layers: int = 6,
        num_cams: int = 6,
        num_levels: int = 4,
        code_size: int = CODE_DIM,
        pc_range: Sequence[float] = PC_RANGE,
        sampler: Sampler | None = None,
        num_heads: int = 8,
        feedforward_dims: int = 512,
        dropout: float = 0.1,
        num_proposals: int = 0,
    ) -> None:
        super().__init__()
        for name, value in (
            ("num_classes", num_classes),
            ("num_queries", num_queries),
            ("num_layers", num_layers),
        ):
            if value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        if not isinstance(num_proposals, int) or num_proposals < 0:
            raise ValueError(f"num_proposals: expected a non-negative int, got {num_proposals!r}")
        if code_size < 5:
            raise ValueError(f"code_size: expected >= 5 (cx, cy, log w, log l, cz, ...), got {code_size!r}")
        self.num_classes = num_classes
        self.num_queries = num_queries
        self.embed_dims = embed_dims
        self.num_cams = num_cams
        self.num_levels = num_levels
        self.code_size = code_size
        self.pc_range = _check_pc_range(pc_range)
        self.query_embedding = nn.Embedding(num_queries, 2 * embed_dims)
        self.reference_points = nn.Linear(embed_dims, 3)
        self.num_proposals = num_proposals
        if num_proposals:
            # Queries given per sample (detr3d.models.proposals): content from the class, position from
            # the point, encoded as the cross-attention encodes reference points.
            self.proposal_content = nn.Embedding(num_classes, embed_dims)
            self.proposal_position = nn.Sequential(
                nn.Linear(3, embed_dims),
                nn.LayerNorm(embed_dims),
                nn.ReLU(inplace=True),
                nn.Linear(embed_dims, embed_dims),
            )
        self.layers = nn.ModuleList(
            DecoderLayer(
                Detr3DCrossAttention(embed_dims, num_cams, num_levels, dropout, self.pc_range, sampler),
                num_heads,
                feedforward_dims,
                dropout,
            )
            for _ in range(num_layers)
        )
        self.cls_branches = nn.ModuleList(_cls_branch(embed_dims, num_classes) for _ in range(num_layers))
        self.reg_branches = nn.ModuleList(_reg_branch(embed_dims, code_size) for _ in range(num_layers))
        if num_proposals:  # start every layer's boxes at the proposals: a random centre offset of 0.1 in
            # logit space moves a box ~2.5 m at the centre of the range, more than the proposals' error
            with torch.no_grad():
                for branch in self.reg_branches:
                    branch[-1].weight[[0, 1, 4]] = 0.0
                    branch[-1].bias[[0, 1, 4]] = 0.0
        self._init_transformer()

    def _init_transformer(self) -> None:
        """The original Detr3DTransformer.init_weights: xavier-uniform every matrix of the decoder, then the
        cross-attention's own init, then reference_points xavier with bias 0. Branches and the query
        embedding keep PyTorch's defaults (N(0, 1) for the embedding)."""
        for p in self.layers.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        for layer in self.layers:
            layer.cross_attn.reset_parameters()
        nn.init.xavier_uniform_(self.reference_points.weight)
        nn.init.zeros_(self.reference_points.bias)

    @property
    def num_layers(self) -> int:
        return len(self.layers)

    def set_sampler(self, sampler: Sampler | None) -> None:
        """Swap the sampling op of every layer (None: the fused `detr3d_ops.feature_sampling`)."""
        for layer in self.layers:
            layer.cross_attn.sampler = detr3d_ops.feature_sampling if sampler is None else sampler

    def _split_queries(self) -> tuple[Tensor, Tensor]:
        """(query_pos, query), each (Q, C): first half of the embedding is the position, second the content."""
        query_pos, query = torch.split(self.query_embedding.weight, self.embed_dims, dim=1)
        return query_pos, query

    def initial_reference_points(self) -> Tensor:
        """The learned query priors (Q, 3) in [0, 1] (normalised by pc_range): where layer 0 samples."""
        return self.reference_points(self._split_queries()[0]).sigmoid()

    def _box_code(self, reg: Tensor, reference_points: Tensor) -> tuple[Tensor, Tensor]:
        """reg (B, Q, code_size), reference_points (B, Q, 3) -> (box code with centre in metres, centre (B, Q, 3)
        in [0, 1])."""
        offsets = torch.cat((reg[..., 0:2], reg[..., 4:5]), -1)
        centre = (offsets + inverse_sigmoid(reference_points)).sigmoid()
        metric = range_to_metres(centre, self.pc_range)
        code = torch.cat((metric[..., 0:2], reg[..., 2:4], metric[..., 2:3], reg[..., 5:]), -1)
        return code, centre

    def _check_inputs(self, feats: Sequence[Tensor], lidar2img: Tensor) -> None:
        if isinstance(feats, Tensor) or len(feats) != self.num_levels:
            raise ValueError(f"feats: expected a list of {self.num_levels} tensors (B, N, C, H_l, W_l)")
        B = feats[0].shape[0]
        for level, f in enumerate(feats):
            if (
                f.dim() != 5
                or f.shape[0] != B
                or f.shape[1] != self.num_cams
                or f.shape[2] != self.embed_dims
            ):
                raise ValueError(
                    f"feats[{level}]: expected (B={B}, N={self.num_cams}, C={self.embed_dims}, H, W), "
                    f"got {tuple(f.shape)}"
                )
        if tuple(lidar2img.shape) != (B, self.num_cams, 4, 4):
            raise ValueError(
                f"lidar2img: expected ({B}, {self.num_cams}, 4, 4), got {tuple(lidar2img.shape)}"
            )

    def _check_proposals(self, proposals: Mapping[str, Tensor] | None, batch: int) -> None:
        if not self.num_proposals:
            if proposals is not None:
                raise ValueError("proposals: this head has num_proposals=0; pass None")
            return
        if proposals is None:
            raise ValueError(
                f"proposals: this head expects {self.num_proposals} proposals per sample, got None"
            )
        expected = {"reference_points": (batch, self.num_proposals, 3), "labels": (batch, self.num_proposals)}
        for key, shape in expected.items():
            value = proposals.get(key)
            if value is None or tuple(value.shape) != shape:
                got = None if value is None else tuple(value.shape)
                raise ValueError(f"proposals[{key!r}]: expected shape {shape}, got {got}")
        prior = proposals.get("class_prior")
        if prior is not None and tuple(prior.shape) != (batch, self.num_proposals, self.num_classes):
            raise ValueError(
                f"proposals['class_prior']: expected shape {(batch, self.num_proposals, self.num_classes)}, "
                f"got {tuple(prior.shape)}"
            )
        labels = proposals["labels"]
        if torch.compiler.is_exporting():  # values are not known while tracing (the dense head made them)
            return
        if labels.is_floating_point() or int(labels.min()) < 0 or int(labels.max()) >= self.num_classes:
            raise ValueError(f"proposals['labels']: expected class indices in [0, {self.num_classes})")

    def forward(
        self,
        feats: Sequence[Tensor],
        lidar2img: Tensor,
        image_size: Sequence[float],
        proposals: Mapping[str, Tensor] | None = None,
    ) -> list[dict[str, Tensor]]:
        """feats L x (B, N, C, H_l, W_l); lidar2img (B, N, 4, 4); image_size (H, W) of the padded image;
        ``proposals`` (only with ``num_proposals > 0``): ``reference_points`` (B, P, 3) in [0, 1] and class
        ``labels`` (B, P) of P = num_proposals extra queries per sample, appended after the learned ones,
        and optionally ``class_prior`` (B, P, num_classes), detached logits added to every layer's class
        logits of those queries (the dense head's score of the peak: the decoder learns a correction).

        Returns one dict per layer: ``cls_logits`` (B, Q, num_classes), ``box_code`` (B, Q, code_size) with
        centres in metres, ``reference_points`` (B, Q, 3) in [0, 1], the points the layer sampled at
        (Q = num_queries + num_proposals).
        """
        self._check_inputs(feats, lidar2img)
        B = feats[0].shape[0]
        self._check_proposals(proposals, B)
        query_pos, query = (t.unsqueeze(0).expand(B, -1, -1) for t in self._split_queries())
        # The priors (B, Q, 3) are not detached: layer 0's box loss trains them (as the original).
        reference = self.initial_reference_points().unsqueeze(0).expand(B, -1, -1)
        if proposals is not None:
            points = proposals["reference_points"].detach().to(reference.dtype)
            query_pos = torch.cat((query_pos, self.proposal_position(inverse_sigmoid(points))), dim=1)
            query = torch.cat((query, self.proposal_content(proposals["labels"].long())), dim=1)
            reference = torch.cat((reference, points), dim=1)
            class_prior = proposals.get("class_prior")
            if class_prior is not None:  # zero for the learned queries
                class_prior = F.pad(class_prior.detach(), (0, 0, self.num_queries, 0))
        else:
            class_prior = None
        # All layers sample the same levels: with the project's samplers they share one feature-gradient
        # buffer per level (detr3d_ops.SharedFeatures) instead of returning six dense gradients to sum.
        known = (detr3d_ops.feature_sampling, detr3d_ops.reference.feature_sampling)
        if all(layer.cross_attn.sampler in known for layer in self.layers):
            feats = detr3d_ops.SharedFeatures(feats)
        outputs = []
        for layer, cls_branch, reg_branch in zip(
            self.layers, self.cls_branches, self.reg_branches, strict=True
        ):
            query = layer(query, query_pos, feats, reference, lidar2img, image_size)
            box_code, centre = self._box_code(reg_branch(query), reference)
            cls_logits = cls_branch(query)
            if class_prior is not None:
                cls_logits = cls_logits + class_prior.to(cls_logits.dtype)
            outputs.append({"cls_logits": cls_logits, "box_code": box_code, "reference_points": reference})
            reference = centre.detach()
        return outputs
