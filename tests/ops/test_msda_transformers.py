"""The transformers drop-ins of detr3d_ops.msda on real clients: transformers models built from small configs
with random weights (nothing downloaded), patched with `use_in_transformers` against unpatched.

The oracles are transformers' own pure-PyTorch code (its `MultiScaleDeformableAttention` layer and the
function-style families' `multi_scale_deformable_attention` / `_v2`), run unpatched; a counter on the op shows
the patched model really runs it.
"""

from __future__ import annotations

import copy
import importlib

import pytest
import torch

transformers = pytest.importorskip("transformers")

import detr3d_ops.msda.transformers as hf  # noqa: E402
from detr3d_ops.msda import use_in_transformers  # noqa: E402

F32, F64 = torch.float32, torch.float64
NO_DROPOUT = {"dropout": 0.0, "attention_dropout": 0.0, "activation_dropout": 0.0}


def _resnet(config_cls):
    return config_cls(
        embedding_size=8,
        hidden_sizes=[8, 16, 24, 32],
        depths=[1, 1, 1, 1],
        layer_type="basic",
        out_features=["stage2", "stage3", "stage4"],
    )


def deformable_detr():
    config = transformers.DeformableDetrConfig(
        backbone_config=_resnet(transformers.ResNetConfig),
        use_timm_backbone=False,
        use_pretrained_backbone=False,
        d_model=32,
        encoder_layers=1,
        decoder_layers=2,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        num_queries=10,
        num_feature_levels=4,
        encoder_n_points=2,
        decoder_n_points=3,
        num_labels=3,
        **NO_DROPOUT,
    )
    return transformers.DeformableDetrForObjectDetection(config), (1, 3, 64, 80)


def _rt_detr_config(config_cls, **extra):
    kwargs = dict(
        backbone_config=_resnet(transformers.RTDetrResNetConfig),
        encoder_hidden_dim=16,
        encoder_in_channels=[16, 24, 32],
        decoder_in_channels=[16, 16, 16],
        encoder_ffn_dim=16,
        d_model=16,
        encoder_layers=1,
        decoder_layers=2,
        decoder_ffn_dim=16,
        num_queries=10,
        num_labels=3,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        decoder_n_points=2,
        hidden_expansion=0.5,
        **NO_DROPOUT,
    )
    return config_cls(**{**kwargs, **extra})


def rt_detr():
    return transformers.RTDetrForObjectDetection(_rt_detr_config(transformers.RTDetrConfig)), (1, 3, 64, 64)


def rt_detr_v2():
    model = transformers.RTDetrV2ForObjectDetection(_rt_detr_config(transformers.RTDetrV2Config))
    return model, (1, 3, 64, 64)


def mask2former():
    backbone = transformers.SwinConfig(
        image_size=64,
        patch_size=4,
        embed_dim=8,
        depths=[1, 1, 1, 1],
        num_heads=[1, 1, 2, 2],
        window_size=4,
        out_features=["stage1", "stage2", "stage3", "stage4"],
    )
    config = transformers.Mask2FormerConfig(
        backbone_config=backbone,
        feature_size=32,
        mask_feature_size=32,
        hidden_dim=32,
        encoder_feedforward_dim=16,
        dim_feedforward=16,
        encoder_layers=1,
        decoder_layers=2,
        num_attention_heads=2,
        num_queries=5,
        num_labels=3,
        common_stride=4,
        use_pretrained_backbone=False,
        dropout=0.0,
    )
    return transformers.Mask2FormerForUniversalSegmentation(config), (1, 3, 64, 64)


FAMILIES = {"deformable_detr": deformable_detr, "rt_detr": rt_detr, "rt_detr_v2": rt_detr_v2}
FAMILIES["mask2former"] = mask2former


def build(family: str, seed: int = 0):
    """The model with every parameter moved off its structured init (zero offsets, uniform weights would put
    every sample on a pixel centre), and its input."""
    torch.manual_seed(seed)
    model, shape = FAMILIES[family]()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model, torch.randn(shape)


def outputs(model, images) -> dict[str, torch.Tensor]:
    out = model(pixel_values=images)
    return {k: v for k, v in out.items() if isinstance(v, torch.Tensor) and v.is_floating_point()}


@pytest.fixture
def op_calls(monkeypatch):
    """Counts the calls of the op made by the drop-ins."""
    calls = [0]
    op = hf._msda_op

    def counting(*args):
        calls[0] += 1
        return op(*args)

    monkeypatch.setattr(hf, "_msda_op", counting)
    return calls


def _close(actual: dict, expected: dict, atol: float) -> None:
    assert actual.keys() == expected.keys()
    for key in expected:
        torch.testing.assert_close(actual[key], expected[key], atol=atol, rtol=atol, msg=key)


@pytest.mark.parametrize("family", list(FAMILIES))
def test_patched_forward_equals_unpatched(family, op_calls):
    model, images = build(family)
    model.eval()
    with torch.no_grad():
        expected = outputs(model, images)
        with use_in_transformers(model):
            actual = outputs(model, images)
    assert op_calls[0] >= 1, "the patched model did not run the op"
    _close(actual, expected, 1e-5)


def _training_step(model, images, seed=1):
    """Gradients of every parameter of a fixed random linear loss over every output."""
    model.train()
    model.zero_grad(set_to_none=True)
    out = outputs(model, images)
    generator = torch.Generator().manual_seed(seed)
    loss = sum((v * torch.randn(v.shape, generator=generator)).sum() for _, v in sorted(out.items()))
    loss.backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("family", ["deformable_detr", "rt_detr", "rt_detr_v2"])
def test_training_step_gradients_equal_unpatched(family, op_calls):
    model, images = build(family, seed=2)
    expected = _training_step(model, images)
    with use_in_transformers(model):
        actual = _training_step(model, images)
    assert op_calls[0] >= 2
    assert len(expected) > 20
    _close(actual, expected, 1e-4)


@pytest.mark.slow
def test_training_step_gradients_equal_unpatched_mask2former(op_calls):
    model, images = build("mask2former", seed=2)
    expected = _training_step(model, images)
    with use_in_transformers(model):
        actual = _training_step(model, images)
    assert op_calls[0] >= 1
    _close(actual, expected, 1e-4)


def _references(model):
    """Every object use_in_transformers may replace: (parent, child name, child) and module functions."""
    children = [(p, n, c) for p in model.modules() for n, c in p._modules.items()]
    attributes = [(m, m.__dict__.get(hf._INSTANCE_ATTRIBUTE)) for m in model.modules()]
    modules = {importlib.import_module(type(m).__module__) for m in model.modules()}
    functions = [(mod, name, mod.__dict__.get(name)) for mod in modules for name in hf._FUNCTION_NAMES]
    return children, attributes, functions


@pytest.mark.parametrize("family", ["deformable_detr", "rt_detr_v2"])
def test_remove_restores_the_original_model(family):
    model, images = build(family, seed=3)
    never_patched = copy.deepcopy(model).eval()
    model.eval()
    children, attributes, functions = _references(model)
    handle = use_in_transformers(model)
    assert handle.layers or handle.functions
    with torch.no_grad():
        outputs(model, images)
    handle.remove()
    handle.remove()  # a second call does nothing
    assert [(p, n, c) for p, n, c in _references(model)[0]] == children
    assert all(p._modules[n] is c for p, n, c in children)
    assert all(m.__dict__.get(hf._INSTANCE_ATTRIBUTE) is a for m, a in attributes)
    assert all(mod.__dict__.get(name) is f for mod, name, f in functions)
    with torch.no_grad():
        after, expected = outputs(model, images), outputs(never_patched, images)
    for key in expected:
        assert torch.equal(after[key], expected[key]), key


def test_state_dict_and_module_names_unchanged():
    model, _ = build("deformable_detr")
    keys = list(model.state_dict())
    with use_in_transformers(model) as handle:
        assert list(model.state_dict()) == keys
        assert len(handle.layers) == 3  # 1 encoder + 2 decoder layers
        assert all(isinstance(model.get_submodule(name), hf._CpuLayer) for name in handle.layers)


def test_function_patch_shared_by_two_models_reverts_in_any_order(op_calls):
    module = importlib.import_module(transformers.RTDetrV2ForObjectDetection.__module__)
    original = module.multi_scale_deformable_attention_v2
    first, images = build("rt_detr_v2")
    second, _ = build("rt_detr_v2", seed=1)
    a, b = use_in_transformers(first), use_in_transformers(second)
    assert module.multi_scale_deformable_attention_v2 is not original
    a.remove()  # the first handle's removal leaves the second model patched
    with torch.no_grad():
        second.eval()(pixel_values=images)
    assert op_calls[0] >= 2
    b.remove()
    assert module.multi_scale_deformable_attention_v2 is original


def test_d_fine_attribute_patch(op_calls):
    config = _rt_detr_config(
        transformers.DFineConfig, decoder_n_points=[3, 2, 1], num_feature_levels=3, decoder_offset_scale=0.5
    )
    torch.manual_seed(0)
    model = transformers.DFineForObjectDetection(config).eval()
    images = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        expected = outputs(model, images)
        with use_in_transformers(model) as handle:
            assert handle.attributes and not handle.functions  # the captured function, not the module global
            actual = outputs(model, images)
    assert op_calls[0] >= 2
    _close(actual, expected, 1e-5)


def test_survives_transformers_rekernelization(op_calls):
    pytest.importorskip("kernels")
    model, images = build("deformable_detr")
    model.set_use_kernels(True)  # what from_pretrained does by default: re-kernelizes on train() / eval()
    with use_in_transformers(model):
        model.train()
        model.eval()
        with torch.no_grad():
            outputs(model, images)
    assert op_calls[0] == 3


def test_kernels_mapping_route(op_calls):
    kernels = pytest.importorskip("kernels")
    model, images = build("deformable_detr")
    model.eval()
    with torch.no_grad():
        expected = outputs(model, images)
        with kernels.use_kernel_mapping(hf.kernels_mapping()):
            model.set_use_kernels(True)
        actual = outputs(model, images)
        model.reset_kernels()
    assert op_calls[0] == 3
    _close(actual, expected, 1e-5)


# --- the layer and the functions against transformers' pure-PyTorch code, float64 ------------------------------


def _problem(dtype, seed, shapes=((5, 7), (3, 4), (2, 2)), points=(2, 2, 2), bs=2, Q=6, heads=2, head_dim=4):
    g = torch.Generator().manual_seed(seed)
    K = sum(h * w for h, w in shapes)
    value = torch.randn(bs, K, heads, head_dim, generator=g, dtype=dtype)
    loc = torch.rand(bs, Q, heads, sum(points), 2, generator=g, dtype=dtype) * 1.4 - 0.2  # some outside
    w = torch.rand(bs, Q, heads, sum(points), generator=g, dtype=dtype)
    return value, list(shapes), loc, w


def _grads(fn, tensors, seed=5):
    tensors = [t.detach().requires_grad_(True) for t in tensors]
    out = fn(*tensors)
    grad_out = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
    grads = torch.autograd.grad(
        out, [t for t in tensors if t.is_floating_point()], grad_out, allow_unused=True
    )
    return [out.detach(), *[g if g is not None else torch.zeros(()) for g in grads]]


def _assert_all_close(actual, expected, tol):
    for i, (a, e) in enumerate(zip(actual, expected, strict=True)):
        torch.testing.assert_close(a, e, atol=tol, rtol=tol, msg=f"output {i}")


@pytest.mark.parametrize("dtype", [F64, F32])
def test_layer_equals_transformers_layer(dtype):
    module = importlib.import_module(transformers.DeformableDetrModel.__module__)
    value, shapes, loc, w = _problem(dtype, seed=10)
    loc, w = loc.unflatten(3, (3, 2)), w.unflatten(3, (3, 2))
    shapes_t = torch.tensor(shapes)
    starts = torch.tensor([0, 35, 47])

    def run(layer):
        return lambda v, x, a: layer(v, shapes_t, shapes, starts, x, a, 64)

    tol = 1e-12 if dtype == F64 else 1e-5
    expected = _grads(run(module.MultiScaleDeformableAttention()), (value, loc, w))
    _assert_all_close(_grads(run(hf.MultiScaleDeformableAttention()), (value, loc, w)), expected, tol)


@pytest.mark.parametrize("shapes_as", ["list", "tensor"])
def test_function_equals_mask2former_function(shapes_as):
    module = importlib.import_module(transformers.Mask2FormerModel.__module__)
    value, shapes, loc, w = _problem(F64, seed=11)
    loc, w = loc.unflatten(3, (3, 2)), w.unflatten(3, (3, 2))
    given = torch.tensor(shapes) if shapes_as == "tensor" else shapes
    expected = _grads(
        lambda v, x, a: module.multi_scale_deformable_attention(v, shapes, x, a), (value, loc, w)
    )
    actual = _grads(lambda v, x, a: hf.multi_scale_deformable_attention(v, given, x, a), (value, loc, w))
    _assert_all_close(actual, expected, 1e-12)


@pytest.mark.parametrize("method", ["default", "discrete"])
@pytest.mark.parametrize("points", [(2, 2, 2), (3, 1, 2), (0, 2, 1)])
def test_v2_function_equals_rt_detr_v2_function(method, points):
    module = importlib.import_module(transformers.RTDetrV2Model.__module__)
    value, shapes, loc, w = _problem(F64, seed=12, points=points)
    if method == "discrete":
        loc = loc.clamp(0, 1)  # transformers' discrete path indexes without bounds below -0.5 / W

    def run(fn):
        return lambda v, x, a: fn(v, shapes, x, a, list(points), method)

    expected = _grads(run(module.multi_scale_deformable_attention_v2), (value, loc, w))
    actual = _grads(run(hf.multi_scale_deformable_attention_v2), (value, loc, w))
    _assert_all_close(actual, expected, 1e-12)


def test_off_the_cpu_the_original_runs():
    """Meta tensors stand for any non-CPU device: the original layer / function gets the call."""
    calls = []

    class Original(torch.nn.Module):
        def forward(self, *args):
            calls.append("layer")
            return args[0]

    def original_function(*args, **kwargs):
        calls.append("function")
        return args[0]

    original_function.__module__ = "transformers.models.x.modeling_x"
    value = torch.zeros(1, 4, 1, 2, device="meta")
    loc, w = torch.zeros(1, 3, 1, 1, 2, 2, device="meta"), torch.zeros(1, 3, 1, 1, 2, device="meta")
    shapes, starts = torch.tensor([[2, 2]], device="meta"), torch.tensor([0], device="meta")
    hf._CpuLayer(Original())(value, shapes, [(2, 2)], starts, loc, w, 64)
    dispatch = hf._dispatcher(original_function, "multi_scale_deformable_attention_v2")
    dispatch(value, [(2, 2)], loc.flatten(3, 4), w.flatten(3, 4), [2])
    dispatch(
        torch.zeros(1, 4, 1, 2),
        [(2, 2)],
        torch.zeros(1, 3, 1, 2, 2),
        torch.zeros(1, 3, 1, 2),
        [2],
        "discrete",
    )
    assert calls == ["layer", "function", "function"]


def test_bad_arguments_name_themselves():
    value, shapes, loc, w = _problem(F64, seed=13)
    with pytest.raises(TypeError, match="model"):
        use_in_transformers("not a model")
    with pytest.raises(ValueError, match="model: found no multi-scale deformable attention"):
        use_in_transformers(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="method"):
        hf.multi_scale_deformable_attention_v2(value, shapes, loc, w, [2, 2, 2], "nearest")
    with pytest.raises(ValueError, match="num_points_list"):
        hf.multi_scale_deformable_attention_v2(value, shapes, loc, w, [2, 2], "default")
    with pytest.raises(ValueError, match="sampling_locations"):
        hf.multi_scale_deformable_attention_v2(value, shapes, loc, w, [2, 2, 1], "default")
    with pytest.raises(ValueError, match="value_spatial_shapes: the levels"):
        hf.multi_scale_deformable_attention(
            value, [(5, 7), (3, 4)], loc.unflatten(3, (3, 2)), w.unflatten(3, (3, 2))
        )
    with pytest.raises(TypeError, match="value_spatial_shapes"):
        hf.multi_scale_deformable_attention(value, torch.tensor(shapes, dtype=F64), loc, w)
    with pytest.raises(ValueError, match="value_spatial_shapes"):
        hf.multi_scale_deformable_attention(value, [(5, 7, 1)], loc, w)


def test_model_loaded_with_from_pretrained(tmp_path, op_calls):
    """The way users get a model: from_pretrained (here from a local save), which kernelizes it by default."""
    built, images = build("deformable_detr")
    built.save_pretrained(tmp_path)
    model = type(built).from_pretrained(tmp_path).eval()
    with torch.no_grad():
        expected = outputs(model, images)
        with use_in_transformers(model):
            model.train()  # a mode change re-kernelizes a model loaded with use_kernels
            model.eval()
            actual = outputs(model, images)
    assert op_calls[0] == 3
    _close(actual, expected, 1e-5)
    kernels = pytest.importorskip("kernels")
    with kernels.use_kernel_mapping(hf.kernels_mapping()):
        routed = type(built).from_pretrained(tmp_path).eval()
    with torch.no_grad():
        _close(outputs(routed, images), expected, 1e-5)
    assert op_calls[0] == 6
