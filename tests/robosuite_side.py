"""The robosuite side venv of the tests that run robosuite 1.4.0 + MuJoCo 2.3.7 (LIBERO's versions).

GEOVLA_ROBOSUITE_PYTHON names its python (`bash .ci/robosuite_venv.sh DIR` makes one; .ci/run does and sets
GEOVLA_REQUIRE_ROBOSUITE=1, which turns a missing venv into a failure instead of a skip)."""

import os

import pytest

SIDE_PYTHON = os.environ.get("GEOVLA_ROBOSUITE_PYTHON", "")
REQUIRED = os.environ.get("GEOVLA_REQUIRE_ROBOSUITE") == "1"
needs_robosuite = pytest.mark.skipif(
    not REQUIRED and not (SIDE_PYTHON and os.path.exists(SIDE_PYTHON)),
    reason="needs robosuite 1.4.0 + MuJoCo 2.3.7 in a side venv: set GEOVLA_ROBOSUITE_PYTHON to its python "
           "(`bash .ci/robosuite_venv.sh DIR` makes one; .ci/run does)")
