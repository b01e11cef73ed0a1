"""VoVNet backbone: original DETR3D/DD3D key names and shapes, outputs, a functional OSA forward, freezing.

The expected keys and the functional forward are written from docs/vovnet_facts.md (read off DETR3D's
``projects/mmdet3d_plugin/models/backbones/vovnet.py``), not from detr3d/models/vovnet.py.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from detr3d.models.backbone import FrozenBatchNorm2d
from detr3d.models.vovnet import VoVNet

# (stem, stage_conv_ch, stage_out_ch, layer_per_block, block_per_stage, dw), from the facts file.
SPECS = {
    "V-99-eSE": ((64, 64, 128), (128, 160, 192, 224), (256, 512, 768, 1024), 5, (1, 3, 9, 3), False),
    "V-19-slim-dw-eSE": ((64, 64, 64), (64, 80, 96, 112), (112, 256, 384, 512), 3, (1, 1, 1, 1), True),
}
#: Parameters (weights and biases, no BN statistics) of the original V-99-eSE module.
V99_PARAMS = 69_523_520
ALL = ("stem", "stage2", "stage3", "stage4", "stage5")


def original_shapes(spec: str) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the original ``VoVNet(spec)`` state dict, from the naming scheme in the facts."""
    stem, conv_ch, out_ch, n_layers, n_blocks, dw = SPECS[spec]
    shapes: dict[str, tuple[int, ...]] = {}

    def bn(name: str, c: int) -> None:
        for suffix in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{name}.{suffix}"] = (c,)
        shapes[f"{name}.num_batches_tracked"] = ()

    def unit(prefix: str, cin: int, cout: int, k: int) -> None:  # conv3x3 / conv1x1
        shapes[f"{prefix}/conv.weight"] = (cout, cin, k, k)
        bn(f"{prefix}/norm", cout)

    def dw_unit(prefix: str, cin: int, cout: int) -> None:  # dw_conv3x3
        shapes[f"{prefix}/dw_conv3x3.weight"] = (cout, cin // cout, 3, 3)
        shapes[f"{prefix}/pw_conv1x1.weight"] = (cout, cin, 1, 1)
        bn(f"{prefix}/pw_norm", cout)

    unit("stem.stem_1", 3, stem[0], 3)
    for j in (2, 3):
        if dw:
            dw_unit(f"stem.stem_{j}", stem[j - 2], stem[j - 1])
        else:
            unit(f"stem.stem_{j}", stem[j - 2], stem[j - 1], 3)
    cin = stem[2]
    for s in range(2, 6):
        c, out = conv_ch[s - 2], out_ch[s - 2]
        for b in range(1, n_blocks[s - 2] + 1):
            name = f"OSA{s}_{b}"
            p = f"stage{s}.{name}"
            block_in = cin if b == 1 else out
            layer_in = block_in
            for i in range(n_layers):
                if dw:
                    dw_unit(f"{p}.layers.{i}.{name}_{i}", c, c)
                else:
                    unit(f"{p}.layers.{i}.{name}_{i}", layer_in, c, 3)
                layer_in = c
            if dw and block_in != c:
                unit(f"{p}.conv_reduction.{name}_reduction_0", block_in, c, 1)
            unit(f"{p}.concat.{name}_concat", block_in + n_layers * c, out, 1)
            shapes[f"{p}.ese.fc.weight"] = (out, out, 1, 1)
            shapes[f"{p}.ese.fc.bias"] = (out,)
        cin = out
    return shapes


def randomize_norms(model: nn.Module, seed: int = 0) -> None:
    """Non-identity BN statistics and affine terms (and random eSE biases), reproducibly."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d | FrozenBatchNorm2d):
                c = m.num_features
                m.weight.copy_(torch.rand(c, generator=g) + 0.5)
                m.bias.copy_(torch.randn(c, generator=g) * 0.1)
                m.running_mean.copy_(torch.randn(c, generator=g) * 0.1)
                m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            elif isinstance(m, nn.Conv2d) and m.bias is not None:
                m.bias.copy_(torch.randn(m.out_channels, generator=g) * 0.1)


# --- functional reference, from the facts ---------------------------------------------------------------


def f_unit(x: Tensor, sd: dict[str, Tensor], prefix: str, stride: int = 1) -> Tensor:
    """conv (padding k // 2, no bias) -> eval BatchNorm -> ReLU."""
    w = sd[f"{prefix}/conv.weight"]
    x = F.conv2d(x, w, stride=stride, padding=w.shape[-1] // 2)
    n = f"{prefix}/norm"
    x = F.batch_norm(
        x,
        sd[f"{n}.running_mean"],
        sd[f"{n}.running_var"],
        sd[f"{n}.weight"],
        sd[f"{n}.bias"],
        False,
        0.0,
        1e-5,
    )
    return F.relu(x)


def f_osa(x: Tensor, sd: dict[str, Tensor], prefix: str, name: str, n_layers: int, identity: bool) -> Tensor:
    """[input, layer_0, .., layer_{L-1}] -> cat -> 1x1 unit -> eSE (hsigmoid) -> (+ input)."""
    feats = [x]
    y = x
    for i in range(n_layers):
        y = f_unit(y, sd, f"{prefix}.layers.{i}.{name}_{i}")
        feats.append(y)
    z = f_unit(torch.cat(feats, dim=1), sd, f"{prefix}.concat.{name}_concat")
    gate = F.conv2d(
        z.mean(dim=(2, 3), keepdim=True), sd[f"{prefix}.ese.fc.weight"], sd[f"{prefix}.ese.fc.bias"]
    )
    z = z * (F.relu6(gate + 3.0) / 6.0)
    return z + x if identity else z


def f_vovnet99(x: Tensor, sd: dict[str, Tensor]) -> list[Tensor]:
    """The whole non-depthwise network: stem, then per stage (max-pool 3/2 ceil for stages 3-5) OSA blocks."""
    _, _, _, n_layers, n_blocks, _ = SPECS["V-99-eSE"]
    x = f_unit(x, sd, "stem.stem_1", stride=2)
    x = f_unit(x, sd, "stem.stem_2")
    x = f_unit(x, sd, "stem.stem_3", stride=2)
    outs = []
    for s in range(2, 6):
        if s > 2:
            x = F.max_pool2d(x, 3, 2, ceil_mode=True)
        for b in range(1, n_blocks[s - 2] + 1):
            x = f_osa(x, sd, f"stage{s}.OSA{s}_{b}", f"OSA{s}_{b}", n_layers, identity=b > 1)
        outs.append(x)
    return outs


def pooled(n: int) -> int:
    return math.ceil((n - 3) / 2) + 1


# --- tests ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def v99() -> VoVNet:
    """The config's V-99-eSE in eval mode, default init; tests using it must not modify it."""
    return VoVNet("V-99-eSE", frozen_stages=1, norm_eval=True).eval()


@pytest.fixture(scope="module")
def v99_ref() -> VoVNet:
    """V-99-eSE in float64 with random non-identity BN statistics, eval mode; read-only."""
    model = VoVNet("V-99-eSE").double()
    randomize_norms(model, seed=3)
    return model.eval()


@pytest.mark.parametrize("spec", list(SPECS))
def test_state_dict_matches_original_keys_and_shapes(spec, v99):
    model = v99 if spec == "V-99-eSE" else VoVNet(spec)
    expected = original_shapes(spec)
    got = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert set(got) == set(expected)
    assert got == expected


def test_v99_parameter_count_and_channels(v99):
    model = v99
    n = sum(p.numel() for p in model.parameters())
    expected = sum(
        math.prod(s)
        for k, s in original_shapes("V-99-eSE").items()
        if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))
    )
    assert n == expected == V99_PARAMS
    assert model.out_channels == [256, 512, 768, 1024]
    assert model.out_strides == [4, 8, 16, 32]


@pytest.mark.slow
def test_prefixed_checkpoint_loads_strictly():
    """An ``img_backbone.*`` checkpoint built from the expected keys loads after stripping the prefix."""
    g = torch.Generator().manual_seed(1)
    ckpt = {}
    for k, s in original_shapes("V-99-eSE").items():
        ckpt[f"img_backbone.{k}"] = (
            torch.tensor(7) if k.endswith("num_batches_tracked") else torch.randn(s, generator=g)
        )
    ckpt["img_neck.lateral_convs.0.conv.weight"] = torch.zeros(1)
    stripped = {k.removeprefix("img_backbone."): v for k, v in ckpt.items() if k.startswith("img_backbone.")}
    model = VoVNet("V-99-eSE")
    model.load_state_dict(stripped, strict=True)
    key = "stage4.OSA4_9.concat.OSA4_9_concat/norm.running_var"
    assert torch.equal(model.state_dict()[key], stripped[key])


def test_output_shapes_small_input(v99):
    with torch.no_grad():
        outs = v99(torch.randn(2, 3, 64, 96))
    assert [tuple(o.shape) for o in outs] == [
        (2, 256, 16, 24),
        (2, 512, 8, 12),
        (2, 768, 4, 6),
        (2, 1024, 2, 3),
    ]


def test_odd_sizes_round_as_ceil_mode_pooling():
    model = VoVNet("V-19-slim-dw-eSE", out_features=ALL).eval()
    h, w = 70, 90
    sizes = [((h + 1) // 2 + 1) // 2, ((w + 1) // 2 + 1) // 2]
    expected = [tuple(sizes), tuple(sizes)]
    for _ in range(3):
        sizes = [pooled(sizes[0]), pooled(sizes[1])]
        expected.append(tuple(sizes))
    with torch.no_grad():
        outs = model(torch.randn(1, 3, h, w))
    assert [tuple(o.shape[-2:]) for o in outs] == expected == [(18, 23), (18, 23), (9, 11), (4, 5), (2, 2)]
    assert [o.shape[1] for o in outs] == model.out_channels == [64, 112, 256, 384, 512]
    assert model.out_strides == [4, 4, 8, 16, 32]


@pytest.mark.parametrize("block, identity", [("OSA3_1", False), ("OSA3_2", True)])
def test_osa_module_matches_functional_reference(block, identity, v99_ref):
    model = v99_ref
    module = getattr(model.stage3, block)
    cin = 256 if block == "OSA3_1" else 512
    x = torch.randn(2, cin, 7, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    sd = {k: v for k, v in model.state_dict().items()}
    with torch.no_grad():
        got = module(x)
        ref = f_osa(x, sd, f"stage3.{block}", block, 5, identity)
    assert got.shape == (2, 512, 7, 9)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-6)
    if identity:  # the residual is really there: the reference without it differs
        assert (f_osa(x, sd, f"stage3.{block}", block, 5, False) - got).abs().max() > 1e-3


def test_whole_network_matches_functional_reference(v99_ref):
    model = v99_ref
    x = torch.randn(1, 3, 64, 96, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        got = model(x)
        ref = f_vovnet99(x, model.state_dict())
    for a, b in zip(got, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_frozen_norm_matches_batch_norm_in_eval():
    model = VoVNet("V-39-eSE").double()
    randomize_norms(model, seed=5)
    model.eval()
    frozen = VoVNet("V-39-eSE", norm="frozen").double()
    frozen.load_state_dict(model.state_dict(), strict=True)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in frozen.modules())
    assert not any(k.endswith("num_batches_tracked") for k in frozen.state_dict())
    x = torch.randn(1, 3, 32, 32, dtype=torch.float64)
    with torch.no_grad():
        for a, b in zip(model(x), frozen.train()(x), strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


def _bn_stats(model: nn.Module) -> dict[str, Tensor]:
    return {k: v.clone() for k, v in model.state_dict().items() if "running" in k or "num_batches" in k}


def test_config_freezing_frozen_stages_1_norm_eval():
    """DETR3D's config: stem + stage2 frozen; every BN in eval under train(); stage3-5 BN affine trains."""
    model = VoVNet("V-99-eSE", frozen_stages=1, norm_eval=True).train()
    for name, p in model.named_parameters():
        assert p.requires_grad == (not name.startswith(("stem.", "stage2."))), name
    assert model.training
    assert all(not m.training for m in model.modules() if isinstance(m, nn.BatchNorm2d))
    assert not model.stem.training and not model.stage2.training
    assert model.stage3.OSA3_1.training  # non-BN modules of trainable stages follow the mode
    before = _bn_stats(model)
    outs = model(torch.randn(2, 3, 32, 32))
    sum(o.mean() for o in outs).backward()
    after = _bn_stats(model)
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert model.stem._modules["stem_1/conv"].weight.grad is None
    assert model.stage2.OSA2_1.ese.fc.weight.grad is None
    bn3 = model.stage3.OSA3_1.layers[0]._modules["OSA3_1_0/norm"]
    assert bn3.weight.grad is not None and bn3.weight.grad.abs().sum() > 0
    # eval -> train round trip keeps the frozen state
    model.eval().train()
    assert all(not m.training for m in model.modules() if isinstance(m, nn.BatchNorm2d))


def test_frozen_stages_without_norm_eval():
    model = VoVNet("V-19-slim-dw-eSE", frozen_stages=1, norm_eval=False).train()
    before = _bn_stats(model)
    model(torch.randn(2, 3, 64, 64))
    after = _bn_stats(model)
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed
    assert all(k.startswith(("stage3.", "stage4.", "stage5.")) for k in changed)
    assert any(k.startswith("stage3.") and k.endswith("running_mean") for k in changed)


@pytest.mark.parametrize(
    "frozen_stages, frozen_prefixes", [(-1, ()), (0, ("stem.",)), (4, tuple(f"{s}." for s in ALL))]
)
def test_frozen_stages_range(frozen_stages, frozen_prefixes):
    model = VoVNet("V-19-slim-dw-eSE", frozen_stages=frozen_stages)
    for name, p in model.named_parameters():
        assert p.requires_grad == (not name.startswith(frozen_prefixes)), name


def test_out_features_subset_and_order():
    model = VoVNet("V-19-slim-dw-eSE", out_features=("stage3", "stem")).eval()
    called = []
    model.stage4.register_forward_hook(lambda *_: called.append(1))
    with torch.no_grad():
        outs = model(torch.randn(1, 3, 64, 64))
    assert model.out_features == ("stem", "stage3")
    assert [o.shape[1] for o in outs] == model.out_channels == [64, 256]
    assert not called  # stages after the last requested one are not run


@pytest.mark.parametrize(
    "kwargs",
    [
        {"spec_name": "V-98"},
        {"out_features": ()},
        {"out_features": ("stage6",)},
        {"frozen_stages": 5},
        {"norm": "sync"},
    ],
)
def test_invalid_arguments(kwargs):
    with pytest.raises(ValueError):
        VoVNet(**kwargs)
