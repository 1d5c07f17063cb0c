"""Shared fixtures: the default body (loaded once) and the bundled walk."""
from __future__ import annotations

import numpy as np
import pytest

from runtime.body import load_body_model
from runtime.poses.model_assets import DEFAULT_MOTION_PATH


@pytest.fixture(scope="session")
def default_body():
    return load_body_model()


@pytest.fixture(scope="session")
def smpl_body(default_body):
    """The default body as if it were an SMPL-format model file: SMPL's shape space, so the betas of
    SMPL fits and AMASS files apply to it (they do not to the default body's own)."""
    from dataclasses import replace
    return replace(default_body, meta={}, source="smpl_model.npz")


@pytest.fixture(scope="session")
def walk_motion():
    from runtime.poses.bvh import load_bvh
    return load_bvh(DEFAULT_MOTION_PATH)


@pytest.fixture(scope="session")
def walk_seq(default_body):
    from runtime.poses import open_motion
    return open_motion(DEFAULT_MOTION_PATH, body=default_body)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Name the random test order in the summary, which -q keeps (pytest-randomly's own line is in
    the header, which -q drops), so any run can be repeated exactly."""
    seed = getattr(config.option, "randomly_seed", None)
    if isinstance(seed, int):
        terminalreporter.write_line(f"test order: --randomly-seed={seed} (repeat it with that option)")
