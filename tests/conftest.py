"""Settings every test runs under."""

from collections.abc import Iterator

import pytest
import torch as th

from truck_lanes.agents.training import configure_torch


@pytest.fixture(autouse=True)
def _torch_as_a_training_run_sets_it() -> Iterator[None]:
    """Torch as ``python -m truck_lanes.run`` configures it: one thread, subnormals flushed.

    The agent tests build and train models in-process, outside ``train_run``. Left at torch's
    defaults, an FCNN trained for a few hundred steps on the stub env ran its matmuls 5x slower
    here (subnormal weights and activations, and two threads contending on a two-core machine;
    docs/training.md, "Speed"), and the tests then checked a configuration no run uses. A test
    module that needs subnormals (hypothesis draws them) turns the flush off in its own fixture,
    which runs after this one.
    """
    configure_torch()
    yield
    th.set_flush_denormal(False)
