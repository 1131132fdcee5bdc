"""train.precision=bf16: bfloat16 matmuls with float32 master weights (docs/training.md)."""

import logging

import pytest
import torch as th

from truck_lanes.agents import DoubleDQN, net_policy_kwargs
from truck_lanes.agents import manual as manual_mod
from truck_lanes.agents.config import TrainConfig
from truck_lanes.agents.manual import FusedUpdate, q_forward, resolve_precision

from .fixtures import trained
from .stub_env import StubTruckEnv

# The tolerance docs/training.md states for one update in bfloat16 against float32
# (measured on this project's machine: 3 % for the FCNN, 12 % for the CNN).
STEP_TOL = 0.20
"""Relative difference of the parameter step, ‖Δθ_bf16 − Δθ_fp32‖ / ‖Δθ_fp32‖."""
LOSS_TOL = 1e-2
"""Relative difference of the mini-batch loss."""


def one_update(m: DoubleDQN, mm_dtype, idx):
    assert m._engine is not None
    group = m.policy.optimizer.param_groups[0]
    f = FusedUpdate(
        m._engine.spec,
        [tuple(p.shape) for p in m._engine.flat.params],
        gamma=m.gamma,
        alpha=group["alpha"],
        eps=group["eps"],
        max_grad_norm=None,
        compile=False,
        mm_dtype=mm_dtype,
    )
    flat, sq = m._engine.flat.flat.clone(), m._engine.flat.square_avg.clone()
    steps = [th.zeros(()) for _ in m._engine.flat.params]
    loss, _, _ = f(
        flat,
        sq,
        m._engine.target.flat,
        m.replay_buffer.storage(),  # type: ignore[union-attr]
        idx,
        None,
        th.tensor(group["lr"]),
        steps,
        th.zeros(1, 27),
    )
    return flat, sq, loss


@pytest.mark.parametrize("net", ["fcnn", "cnn"])
def test_one_bf16_update_stays_within_the_stated_tolerance_of_fp32(net):
    m = trained(net)
    idx = th.randint(m.replay_buffer.size(), (32,), generator=th.Generator().manual_seed(1))  # type: ignore[union-attr]
    before = m._engine.flat.flat.clone()
    flat32, sq32, loss32 = one_update(m, None, idx)
    flat16, sq16, loss16 = one_update(m, th.bfloat16, idx)
    step32, step16 = flat32 - before, flat16 - before
    assert step32.norm() > 0
    rel_step = float((step16 - step32).norm() / step32.norm())
    assert rel_step < STEP_TOL
    assert rel_step > 0  # it really multiplied in bfloat16
    assert abs(float(loss16 - loss32)) <= LOSS_TOL * abs(float(loss32))
    # The optimizer state stays float32 and close.
    assert sq16.dtype == th.float32
    assert float((sq16 - sq32).norm() / sq32.norm()) < STEP_TOL
    # Q-values of a bfloat16 forward are within bfloat16's rounding of float32's.
    x = m.replay_buffer.storage()[0][:256]  # type: ignore[union-attr]
    q32 = q_forward(m._engine.spec, m._engine.flat.params, x)[0]
    q16 = q_forward(m._engine.spec, m._engine.flat.params, x, th.bfloat16)[0]
    assert q16.dtype == th.float32
    q16, q32 = q16.detach(), q32.detach()
    assert float((q16 - q32).abs().max()) <= 2e-2 * float(q32.abs().max())


def test_fp32_is_the_default():
    assert TrainConfig().precision == "fp32"
    assert DoubleDQN(env=StubTruckEnv("agent2")).precision == "fp32"
    assert resolve_precision("fp32") is None


def test_bf16_reaches_the_update_engine_where_the_cpu_has_amx(monkeypatch):
    monkeypatch.setattr(manual_mod, "_amx_available", lambda: True)
    m = DoubleDQN(
        env=StubTruckEnv("agent2"),
        policy_kwargs=net_policy_kwargs("fcnn"),
        learning_starts=10,
        buffer_size=100,
        seed=0,
        compile_update=True,
        precision="bf16",
    )
    assert m._engine is not None and m._engine.ready(m)
    fused = m._engine.fused
    assert fused is not None and fused.mm_dtype is th.bfloat16
    m.precision = "fp32"
    assert m._engine.ready(m)  # a change of precision rebuilds the update
    fused = m._engine.fused
    assert fused is not None and fused.mm_dtype is None


def test_without_amx_bf16_says_so_once_and_runs_fp32(monkeypatch, caplog):
    monkeypatch.setattr(manual_mod, "_amx_available", lambda: False)
    monkeypatch.setattr(manual_mod, "_warned_no_amx", False)
    with caplog.at_level(logging.WARNING, logger="truck_lanes.agents.manual"):
        assert resolve_precision("bf16") is None
        assert resolve_precision("bf16") is None
    warnings = [r for r in caplog.records if "AMX" in r.getMessage()]
    assert len(warnings) == 1 and "float32" in warnings[0].getMessage()


def test_unknown_precisions_are_rejected_naming_the_field():
    with pytest.raises(ValueError, match=r"train\.precision='fp16' is not allowed: .*fp32, bf16"):
        TrainConfig(precision="fp16")
    with pytest.raises(ValueError, match="precision='half'"):
        DoubleDQN(env=StubTruckEnv("agent2"), precision="half")
