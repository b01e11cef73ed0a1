"""Reliability of detr3d_ops.feature_sampling beyond correctness on small inputs (issue #7).

- Thread safety: the op called concurrently from several Python threads (forward and backward) gives
  bit-identical results to serial calls.
- Large feature gradients come from the op's own huge-page mappings and are ordinary tensors.

64-bit index arithmetic (levels of more than 2^31 elements) is tested in tests/ops/test_ops_64bit.py.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch
from test_ops import evaluate

from detr3d_ops import feature_sampling, reference

F32, F64 = torch.float32, torch.float64


# ---------------------------------------------------------------------------------------------------------
# Thread safety
# ---------------------------------------------------------------------------------------------------------
def _thread_problems():
    return [
        # large enough that the kernels run their parallel paths (work >= 2^15 multiply-adds)
        (op.rig_problem(scale=0.125, B=2, Q=120, P=2, C=32, weights="6d", G=4, dtype=F32), "nchw"),
        (op.rig_problem(scale=0.125, B=1, Q=200, P=1, C=24, dtype=F32), "channels_last"),
        (op.random_rig_problem(seed=3, B=2, Q=30, P=3, C=8, weights="5d", visible=0.7, dtype=F64), "mixed"),
        (op.random_rig_problem(seed=4, B=1, Q=10, P=2, C=3, visible=0.7, dtype=F64), "sliced"),
    ]


def test_concurrent_calls_from_python_threads_equal_serial_calls():
    problems = _thread_problems()
    serial = [evaluate(feature_sampling, p, layout) for p, layout in problems]
    jobs = [i % len(problems) for i in range(6 * len(problems))]
    start = threading.Barrier(4)

    def run(i):
        if i < 4:
            start.wait(timeout=60)  # the first call of every worker starts at the same time
        p, layout = problems[jobs[i]]
        return evaluate(feature_sampling, p, layout)

    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(run, range(len(jobs))))
    for i, (out, mask, grads) in enumerate(results):
        s_out, s_mask, s_grads = serial[jobs[i]]
        assert torch.equal(out, s_out) and torch.equal(mask, s_mask), f"job {i}"
        for g, sg in zip(grads, s_grads, strict=True):
            assert torch.equal(g, sg), f"job {i}"


# ---------------------------------------------------------------------------------------------------------
# Large feature gradients (64-bit index arithmetic: tests/ops/test_ops_64bit.py)
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_large_feature_gradients_in_huge_page_mappings_equal_the_reference(layout):
    """Gradients of 4 MiB and more are mapped by the op itself (2 MiB aligned, huge pages advised); they
    must be ordinary tensors: equal to the reference, in the input's layout, usable by autograd's sums."""
    p = op.rig_problem(
        scale=0.5, levels=2, Q=200, C=32, weights="5d", dtype=torch.float32, seed=5, visible=0.7
    )
    if layout == "channels_last":
        p = op.relayout(p, "channels_last")
    big = p.feats[0]
    assert big.numel() * big.element_size() >= 4 << 20
    grads = {}
    for name, fn in (("op", feature_sampling), ("reference", reference.feature_sampling)):
        q = p.leaves()
        out, _ = fn(**q.kwargs())
        (out.square().sum() + out.sum()).backward()  # two uses of out: autograd adds into the same buffer
        grads[name] = [f.grad for f in q.feats]
    g = grads["op"][0]
    if os.environ.get("DETR3D_HUGE_PAGES", "1") != "0":
        assert g.data_ptr() % (2 << 20) == 0  # the huge-page path was taken
    assert g.stride() == big.stride()
    for a, b in zip(grads["op"], grads["reference"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    g.add_(1.0)  # writable, and freeing it later unmaps it (exercised when the test ends)
    del grads, g
