"""Shared test setup: CPU JAX, and tiny configs/models built once per session (compiles dominate)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_config():
    from configs import libero
    return libero.get_config("tiny")
