"""The ISA variants of the vectorised channel loops (csrc/cpu_isa.h): detection, the DETR3D_ISA override, and the
kernels' claim that every variant gives the same bits (fixed 16-lane reductions, no contraction).

A variant is chosen once per process, so each one runs in a child process started with DETR3D_ISA set.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import op_problems as op  # this folder is on sys.path (pytest's default "prepend" import mode)
import pytest
import torch

import detr3d_ops
from detr3d_ops import _C

ALL_ISAS = ("default", "avx2", "avx512f")
SUPPORTED = _C.supported_isas()
HERE = Path(__file__).resolve().parent
PACKAGE_ROOT = Path(detr3d_ops.__file__).resolve().parents[1]  # the build under test (a sanitized one in CI)


def variant_results() -> dict:
    """Outputs and gradients of channels-last problems (the layout whose loops have ISA variants): float32 and
    float64, channel counts with and without a tail after the 16-lane blocks, groups, the masked average; the
    forward, every gradient, and the accumulate op (through SharedFeatures); and the variant that ran."""
    results: dict = {"isa": _C.cpu_isa()}
    cases = [(torch.float32, 40, 1, "6d"), (torch.float32, 48, 4, "6d"), (torch.float64, 37, 1, "none")]
    cases.append((torch.float64, 64, 2, "6d"))
    for i, (dtype, C, G, weights) in enumerate(cases):
        problem = op.random_rig_problem(
            seed=70 + i, B=2, Q=30, P=2, C=C, weights=weights, G=G, visible=0.7, dtype=dtype
        )
        leaves = op.relayout(problem, "channels_last").leaves()
        out, mask = detr3d_ops.feature_sampling(**leaves.kwargs())
        grads = torch.autograd.grad((out * out).sum(), leaves.tensors())
        kwargs = leaves.kwargs()
        kwargs["feats"] = detr3d_ops.SharedFeatures(kwargs["feats"])
        shared_out, _ = detr3d_ops.feature_sampling(**kwargs)
        shared_grads = torch.autograd.grad((shared_out * shared_out).sum(), leaves.feats)
        results[i] = [out.detach(), mask, *grads, *shared_grads]
    return results


CHILD = "import sys, torch, test_cpu_isa; torch.save(test_cpu_isa.variant_results(), sys.argv[1])"


def _child_env(isa: str | None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("DETR3D_ISA", None)
    if isa is not None:
        env["DETR3D_ISA"] = isa
    paths = [str(PACKAGE_ROOT), str(HERE), env.get("PYTHONPATH", "")]
    env["PYTHONPATH"] = os.pathsep.join(p for p in paths if p)
    return env


def _cpu_flags() -> set[str] | None:
    cpuinfo = Path("/proc/cpuinfo")
    if platform.machine() != "x86_64" or not cpuinfo.exists():
        return None
    for line in cpuinfo.read_text().splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return None


def test_supported_isas_match_the_cpu_flags():
    flags = _cpu_flags()
    if flags is None:
        assert _C.supported_isas() == ["default"]
        return
    expected = ["default"] + [isa for isa in ("avx2", "avx512f") if isa in flags]
    assert _C.supported_isas() == expected


def test_this_process_runs_the_requested_variant():
    """Under .ci/sanitize's per-variant runs, DETR3D_ISA is set: the tests then really ran that variant."""
    requested = os.environ.get("DETR3D_ISA") or SUPPORTED[-1]
    assert _C.cpu_isa() == requested


@pytest.mark.slow
def test_every_variant_gives_the_same_bits(tmp_path):
    """This process's variant against every other supported one, each in a child started with DETR3D_ISA."""
    others = [isa for isa in SUPPORTED if isa != _C.cpu_isa()]
    if not others:
        pytest.skip("this CPU runs only the default variant")
    children = {
        isa: subprocess.Popen(
            [sys.executable, "-c", CHILD, str(tmp_path / f"{isa}.pt")],
            env=_child_env(isa),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for isa in others
    }
    here = variant_results()
    assert here.pop("isa") == _C.cpu_isa()
    for isa, child in children.items():
        output, _ = child.communicate(timeout=900)
        assert child.returncode == 0, f"DETR3D_ISA={isa}: the child failed:\n{output}"
        result = torch.load(tmp_path / f"{isa}.pt")
        assert result.pop("isa") == isa, "the DETR3D_ISA override did not take effect"
        assert result.keys() == here.keys()
        for case, tensors in here.items():
            for k, (a, b) in enumerate(zip(tensors, result[case], strict=True)):
                assert torch.equal(a, b), f"problem {case}, tensor {k}: {isa} differs from {_C.cpu_isa()}"


@pytest.mark.parametrize("isa", ALL_ISAS)
def test_resolve_isa(isa):
    """What DETR3D_ISA=isa selects here: that variant if the CPU supports it, else a ValueError naming both."""
    if isa in SUPPORTED:
        assert _C.resolve_isa(isa) == isa
    else:
        with pytest.raises(ValueError, match=f"DETR3D_ISA={isa}: this CPU does not support {isa}"):
            _C.resolve_isa(isa)


@pytest.mark.parametrize("name", ["sse9", "AVX2", "avx2 ", "", "avx512"])
def test_resolve_isa_rejects_unknown_names(name):
    with pytest.raises(ValueError, match=f"DETR3D_ISA={name}: expected one of default, avx2, avx512f"):
        _C.resolve_isa(name)


BAD_OVERRIDE = """
import torch
import op_problems as op
import detr3d_ops
from detr3d_ops import _C

problem = op.random_rig_problem(seed=80, Q=4, C=4, dtype=torch.float32)
for call in (_C.cpu_isa, lambda: detr3d_ops.feature_sampling(**problem.kwargs())):
    for _ in range(2):  # every call raises, not only the first
        try:
            call()
        except ValueError as e:
            print("ValueError:", str(e).splitlines()[0])
        else:
            print("no error")
"""


@pytest.mark.slow
def test_an_invalid_override_fails_every_call():
    """DETR3D_ISA=sse9 in the environment: the op and cpu_isa() raise ValueError naming it, every time."""
    result = subprocess.run(
        [sys.executable, "-c", BAD_OVERRIDE],
        env=_child_env("sse9"),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert len(lines) == 4 and all(
        line.startswith("ValueError: DETR3D_ISA=sse9: expected one of default, avx2, avx512f")
        for line in lines
    ), result.stdout
