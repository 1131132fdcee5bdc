import gymnasium as gym
import numpy as np
import pytest
import torch as th
from torch import nn
from torch.nn import functional as F

from truck_lanes.agents import DoubleDQN, VehicleConvExtractor, net_policy_kwargs

from .stub_env import StubTruckEnv

OBS_SPACE = gym.spaces.Box(-np.inf, np.inf, shape=(27,), dtype=np.float32)


def make(net: str, agent: str = "agent2", **kw) -> DoubleDQN:
    return DoubleDQN(
        env=StubTruckEnv(agent), policy_kwargs=net_policy_kwargs(net, **kw), buffer_size=100, seed=0
    )


def n_params(model: DoubleDQN) -> int:
    return sum(p.numel() for p in model.q_net.parameters())


def test_parameter_counts_match_spec():
    # CNN: conv1 3·32+32, conv2 32·32+32, dense (32+3)·64+64, out 64·n+n.
    assert n_params(make("cnn", "agent2")) == 128 + 1056 + 2304 + 390 == 3878
    assert n_params(make("cnn", "agent1")) == 128 + 1056 + 2304 + 195
    # FCNN: 27·512+512, 512·512+512, 512·n+n.
    assert n_params(make("fcnn", "agent2")) == 14336 + 262656 + 3078 == 280070


def test_online_and_target_nets_are_separate_copies():
    m = make("cnn")
    for p, q in zip(m.q_net.parameters(), m.q_net_target.parameters(), strict=True):
        assert p.data_ptr() != q.data_ptr()
        assert th.equal(p, q)


def conv1d_reference(ext: VehicleConvExtractor, obs: th.Tensor) -> th.Tensor:
    """The paper's literal formulation with nn.Conv1d modules holding the same weights."""
    conv1 = nn.Conv1d(1, 32, kernel_size=3, stride=3)
    conv2 = nn.Conv1d(32, 32, kernel_size=1)
    with th.no_grad():
        conv1.weight.copy_(ext.conv1.weight.view(32, 1, 3))
        conv1.bias.copy_(ext.conv1.bias)
        conv2.weight.copy_(ext.conv2.weight.view(32, 32, 1))
        conv2.bias.copy_(ext.conv2.bias)
        h = F.relu(conv2(F.relu(conv1(obs[:, None, 3:]))))  # (B, 32, 8)
        assert h.shape[1:] == (32, 8)
        pooled = nn.MaxPool1d(8)(h).squeeze(2)
        return th.cat((pooled, obs[:, :3]), dim=1)


@pytest.mark.parametrize("impl", ["linear", "conv1d"])
def test_extractor_equals_conv1d_formulation(impl):
    th.manual_seed(1)
    ext = VehicleConvExtractor(OBS_SPACE, impl=impl)
    obs = th.randn(64, 27)
    with th.no_grad():
        out = ext(obs)
    assert out.shape == (64, 35)
    th.testing.assert_close(out, conv1d_reference(ext, obs), rtol=1e-5, atol=1e-6)


def test_each_conv_position_sees_one_vehicle():
    ext = VehicleConvExtractor(OBS_SPACE)
    obs = th.zeros(1, 27)
    h0 = F.relu(ext.conv1(obs[:, 3:].view(1, 8, 3)))
    obs[0, 3 + 3 * 5 : 3 + 3 * 6] = th.tensor([0.5, -0.2, 1.0])  # change vehicle 5 only
    h1 = F.relu(ext.conv1(obs[:, 3:].view(1, 8, 3)))
    changed = (h0 != h1).any(dim=2)[0]
    assert changed.tolist() == [i == 5 for i in range(8)]


@pytest.mark.parametrize("agent", ["agent1", "agent2"])
def test_cnn_q_values_invariant_to_vehicle_permutation(agent):
    m = make("cnn", agent)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, size=(16, 27)).astype(np.float32)
    perm = rng.permutation(8)
    veh = obs[:, 3:].reshape(16, 8, 3)[:, perm, :].reshape(16, 24)
    permuted = np.concatenate([obs[:, :3], veh], axis=1)
    assert not np.allclose(obs, permuted)
    with th.no_grad():
        q = m.q_net(th.as_tensor(obs))
        qp = m.q_net(th.as_tensor(permuted))
    th.testing.assert_close(q, qp, rtol=1e-6, atol=1e-6)
    # The FCNN, by contrast, is not invariant.
    f = make("fcnn", agent)
    with th.no_grad():
        assert not th.allclose(f.q_net(th.as_tensor(obs)), f.q_net(th.as_tensor(permuted)))


def test_extractor_rejects_bad_shapes_and_impl():
    with pytest.raises(ValueError, match="3 ego inputs"):
        VehicleConvExtractor(gym.spaces.Box(-1, 1, shape=(26,)))
    with pytest.raises(ValueError, match="impl"):
        VehicleConvExtractor(OBS_SPACE, impl="fft")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="net="):
        net_policy_kwargs("rnn")


@pytest.mark.parametrize(("net", "arch"), [("fcnn", [512, 512]), ("cnn", [64])])
def test_a_net_config_without_hidden_builds_the_papers_net(net, arch):
    """``NetConfig(name=...)`` alone must not give the FCNN the CNN's 64-unit head."""
    from truck_lanes.agents.config import NetConfig

    cfg = NetConfig(name=net)
    assert net_policy_kwargs(cfg.name, hidden=cfg.hidden)["net_arch"] == arch
