"""Shared pytest configuration: hypothesis profiles and the sanitized-build check of .ci/sanitize.

Hypothesis profiles (tests that pin their own ``@settings`` keep them):
  ci    the default: a bounded number of examples, no deadline (2 shared cores), derandomized so that CI runs
        are reproducible; tests/ops/test_ops_fuzz.py runs in well under a minute.
  long  thousands of examples per property, random seeds: ``pytest --hypothesis-profile=long``.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    max_examples=250,
    deadline=None,
    derandomize=True,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "long",
    max_examples=3000,
    deadline=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))  # --hypothesis-profile overrides this


def _loaded_extension() -> Path:
    import detr3d_ops._C

    return Path(detr3d_ops._C.__file__).resolve()


def pytest_report_header(config):
    expected = os.environ.get("DETR3D_EXPECT_EXTENSION_DIR")
    if expected is None:
        return None
    return f"detr3d_ops._C: {_loaded_extension()}"


def pytest_sessionstart(session):
    """Under .ci/sanitize, refuse to run against any build but the sanitized one."""
    expected = os.environ.get("DETR3D_EXPECT_EXTENSION_DIR")
    if expected is not None:
        loaded = _loaded_extension()
        if loaded.parent != Path(expected).resolve():
            raise RuntimeError(f"detr3d_ops._C was loaded from {loaded}, expected the build in {expected}")


@pytest.fixture
def one_thread():
    """Runs the test on one torch thread (restored after): training results are then reproducible and the
    tests do not oversubscribe the 2 shared cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
