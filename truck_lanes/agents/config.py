"""Schemas of a training run, as plain dataclasses (docs/training.md; no Hydra import here).

:func:`config_differences` says how two configs of a run differ (the resume check,
docs/runs.md).

``truck_lanes.run`` registers :class:`RunConfig` in Hydra's ConfigStore, so a typo or a value
of the wrong type in any override fails when the config is composed. The checks that types
cannot express (allowed names, ranges) run in ``__post_init__``, which
``OmegaConf.to_object`` calls when ``train`` converts the composed config.

The defaults are the paper's (Table II of Hoel et al. 2018, docs/training.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from truck_lanes import ENV_IDS
from truck_lanes.envs import AGENTS, SCENARIOS
from truck_lanes.sim.validation import ParamError, check_choice, check_range

NETS = ("fcnn", "cnn")
REPLAYS = ("uniform", "per")
ALGOS = ("dqn", "ensemble")
SAFETY_MODES = ("off", "rules", "on")
"""``safety=`` of a run; the same as :data:`truck_lanes.envs.safety.MODES`."""


def _positive(name: str, value: float, *, zero_ok: bool = False) -> None:
    bound = ">= 0" if zero_ok else "> 0"
    check_range(value > 0 or (zero_ok and value == 0), name, bound, value)


def _unit(name: str, value: float) -> None:
    check_range(0.0 <= value <= 1.0, name, "[0, 1]", value)


@dataclass
class AgentConfig:
    """Which agent of the paper: its action space (docs/environments.md)."""

    name: str = "agent2"
    """"agent1" (lane changes, IDM speed; 3 actions) or "agent2" (lane and speed; 6)."""

    def __post_init__(self) -> None:
        check_choice("agent.name", self.name, AGENTS)


@dataclass
class NetConfig:
    """The Q-network (docs/training.md)."""

    name: str = "cnn"
    """"fcnn" (27→512→512→n) or "cnn" (VehicleConvExtractor, then the 64-unit head)."""
    hidden: list[int] | None = None
    """Hidden layers of the MLP part; None: the paper's for the net, [512, 512] for the FCNN
    and [64] (n_full) for the CNN (a default of either would build the other net wrongly)."""
    n_filters: list[int] = field(default_factory=lambda: [32, 32])
    """CNN filters (n_conv1, n_conv2); unused by the FCNN."""
    conv_impl: str = "linear"
    """How the CNN's convolutions are computed: "linear" (fast) or "conv1d"; same function."""

    def __post_init__(self) -> None:
        check_choice("net.name", self.name, NETS)
        check_choice("net.conv_impl", self.conv_impl, ("linear", "conv1d"))
        check_range(
            len(self.n_filters) == 2,
            "net.n_filters",
            "2 entries [n_conv1, n_conv2]",
            self.n_filters,
        )
        for i, h in enumerate([*(self.hidden or []), *self.n_filters]):
            _positive(f"net layer size #{i}", h)


@dataclass
class EnvConfig:
    """The scenario (docs/environments.md): ``env=highway``, ``overtake`` or ``crossing``."""

    name: str = "highway"
    """The scenario, "highway", "overtake" or "crossing"; it decides the env, the evaluation and
    the run folder."""
    id: str | None = None
    """Gymnasium id of the training env; None (the default) is the scenario's own id
    (``truck_lanes.ENV_IDS``); a custom "module:Id" env of that scenario may be given."""
    sim: dict[str, Any] = field(default_factory=dict)
    """Nested SimParams overrides, e.g. {idm: {T: 1.2}}; applied to training and evaluation."""
    reward: dict[str, Any] = field(default_factory=dict)
    """RewardParams overrides, e.g. {lane_change: -0.5}; applied to training."""

    @property
    def env_id(self) -> str:
        """The gymnasium id in use: ``id``, or the scenario's own where ``id`` is None."""
        return self.id if self.id is not None else ENV_IDS[self.name]

    def __post_init__(self) -> None:
        check_choice("env.name", self.name, SCENARIOS)
        for scenario, env_id in ENV_IDS.items():
            if self.id == env_id and scenario != self.name:
                raise ParamError(
                    f"env.name={self.name!r} contradicts env.id={self.id!r} (the {scenario} "
                    f"env): choose the scenario with env={self.name}, which sets both"
                )
        # Fail here, at start, naming the field, not at the first env step.
        from truck_lanes.envs.truck_env import RewardParams, make_sim_params

        make_sim_params(self.name, dict(self.sim))
        RewardParams.from_overrides(dict(self.reward))


@dataclass
class TrainConfig:
    """Double DQN hyperparameters (paper Table II, docs/training.md).

    The defaults are the one source of the paper's values: DoubleDQN takes its own defaults
    from here.
    """

    total_timesteps: int = 2_000_000
    """Env steps of the run (paper: 2M; 3M for Agent2-FCNN, see conf/agent_net)."""
    learning_rate: float = 2.5e-4
    """RMSProp learning rate η."""
    rmsprop_alpha: float = 0.9
    """RMSProp decay ρ (torch ``alpha``)."""
    rmsprop_eps: float = 1e-7
    """RMSProp ε, added outside the square root as in Keras ≤ 2.2 and torch."""
    gamma: float = 0.99
    """Discount factor γ."""
    buffer_size: int = 500_000
    """Replay memory M_replay [transitions]."""
    learning_starts: int = 50_000
    """N_start: env steps of uniform random actions before learning starts."""
    batch_size: int = 32
    """Mini-batch M_mini."""
    target_update_interval: int = 30_000
    """N_update: env steps between hard target-network copies."""
    train_freq: int = 1
    """Env steps between gradient updates."""
    gradient_steps: int = 1
    """Gradient steps per update."""
    exploration_initial_eps: float = 1.0
    """ε_start."""
    exploration_final_eps: float = 0.1
    """ε_end."""
    exploration_steps: int = 500_000
    """N_ε-end: env steps (absolute, not a fraction of the run) over which ε decays."""
    max_grad_norm: float | None = None
    """Gradient-norm clipping; None (the paper) = no clipping."""
    drop_last_transition: bool = True
    """The paper's replay rule: do not store the last transition of a successful episode."""
    shield_penalty: float | None = None
    """Under ``safety=on``: the reward [-] of an extra, terminal transition stored for each
    action the shield refused (the agent's own action, besides the executed one); None = store
    only the executed action. docs/safety.md, "Shielded training"."""
    compile_update: bool = True
    """``torch.compile`` each whole update (CPU): the same results, faster, after a compile at
    the first update (its time and the gain: docs/training.md, "Speed"). Needs a C++
    compiler; without one, training goes on uncompiled with a warning. See DoubleDQN."""
    precision: str = "fp32"
    """Matmul precision of the compiled update: "fp32", or "bf16" (the hidden layers'
    matmuls in bfloat16 on AMX, with float32 weights, optimizer state and loss; float32
    with a warning on a CPU without AMX). See docs/training.md, "Speed"."""

    RUN_ONLY = ("total_timesteps",)
    """Fields of the run, not of the algorithm."""
    OPTIMIZER = ("rmsprop_alpha", "rmsprop_eps")
    """Fields of the optimizer (they reach it through the policy's ``optimizer_kwargs``)."""

    def algorithm_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :class:`~truck_lanes.agents.dqn.DoubleDQN` set here.

        Every field but :attr:`RUN_ONLY` and :attr:`OPTIMIZER`, by its own name: the one
        place where the dataclass meets the algorithm's signature (a test checks each name
        is one of DoubleDQN's arguments).
        """
        skip = (*self.RUN_ONLY, *self.OPTIMIZER)
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in skip}

    def __post_init__(self) -> None:
        check_choice("train.precision", self.precision, ("fp32", "bf16"))
        for name in (
            "total_timesteps",
            "learning_rate",
            "buffer_size",
            "batch_size",
            "target_update_interval",
            "train_freq",
            "exploration_steps",
        ):
            _positive(f"train.{name}", getattr(self, name))
        for name in ("learning_starts", "gradient_steps", "rmsprop_eps"):
            _positive(f"train.{name}", getattr(self, name), zero_ok=True)
        for name in ("gamma", "rmsprop_alpha", "exploration_initial_eps", "exploration_final_eps"):
            _unit(f"train.{name}", getattr(self, name))
        if self.max_grad_norm is not None:
            _positive("train.max_grad_norm", self.max_grad_norm)
        if self.shield_penalty is not None:
            penalty = self.shield_penalty
            check_range(penalty <= 0, "train.shield_penalty", "<= 0 or None", penalty)
        # A mini-batch is drawn from the memory: a smaller memory cannot hold one.
        check_range(
            self.buffer_size >= self.batch_size,
            "train.buffer_size",
            f">= train.batch_size ({self.batch_size})",
            self.buffer_size,
        )


@dataclass
class ReplayConfig:
    """Which replay memory: the paper's uniform one, or prioritized (docs/training.md).

    The PER defaults are Schaul et al.'s for proportional prioritisation (ICLR 2016,
    https://arxiv.org/abs/1511.05952); this dataclass is their one home (``conf/replay/``
    only chooses the replay, and ``truck_lanes.agents.per`` reads its defaults from here).
    """

    name: str = "uniform"
    """"uniform" (the paper) or "per" (proportional prioritized experience replay)."""
    alpha: float = 0.6
    """PER priority exponent α in (0, 1] (Schaul et al. 2016, Table 3, proportional)."""
    beta0: float = 0.4
    """PER importance-sampling exponent at step 0, in [0, 1] (Schaul et al. 2016, Table 3)."""
    beta_steps: int = 2_000_000
    """Env steps over which β grows linearly from beta0 to 1 (absolute, like
    train.exploration_steps); the paper's 2M-step run, as Schaul et al. reach 1 at the end."""
    eps: float = 1e-6
    """ε > 0 in p = |δ| + ε (Schaul et al. 2016, Sect. 3.3: "a small positive constant";
    1e-6 as in OpenAI Baselines' DQN)."""

    def __post_init__(self) -> None:
        check_choice("replay.name", self.name, REPLAYS)
        check_range(0.0 < self.alpha <= 1.0, "replay.alpha", "(0, 1]", self.alpha)
        _unit("replay.beta0", self.beta0)
        _positive("replay.beta_steps", self.beta_steps)
        _positive("replay.eps", self.eps)


@dataclass
class AlgoConfig:
    """Which algorithm: the paper's Double DQN, or an ensemble of them (docs/ensemble.md).

    ``algo=ensemble`` also sets ε to 0 (``train.exploration_*_eps``: the acting member's
    greedy action is the exploration, as in Hoel et al. 2020).
    """

    name: str = "dqn"
    """"dqn" (Double DQN, the paper) or "ensemble" (K randomized-prior Double DQNs)."""
    n_members: int = 10
    """K, the ensemble's members (>= 2; Hoel et al. 2020: 10). Unused by dqn."""
    prior_scale: float = 90.0
    """β in Q_k = f_k + β·p_k, the weight of each member's fixed random prior network
    (>= 0; docs/ensemble.md, "The prior scale β"). Unused by dqn."""

    def __post_init__(self) -> None:
        check_choice("algo.name", self.name, ALGOS)
        check_range(self.n_members >= 2, "algo.n_members", ">= 2", self.n_members)
        check_range(self.prior_scale >= 0.0, "algo.prior_scale", ">= 0", self.prior_scale)


@dataclass
class EvalConfig:
    """Periodic greedy evaluation (docs/environments.md, "Policies and evaluation")."""

    freq: int = 50_000
    """Env steps between evaluations."""
    n_episodes: int = 1000
    """Evaluation episodes, on the fixed seeds seed_base + i."""
    seed_base: int | None = None
    """First evaluation seed; None = the harness's EVAL_SEED_BASE."""
    save_replay_buffer: bool = True
    """Save the replay buffer with every checkpoint; without it a resume continues with an
    empty buffer."""

    def __post_init__(self) -> None:
        _positive("eval.freq", self.freq)
        _positive("eval.n_episodes", self.n_episodes)
        # Checked now, not at the first evaluation after hours of training.
        if self.seed_base is not None:
            _positive("eval.seed_base", self.seed_base, zero_ok=True)


@dataclass
class RunConfig:
    """One training run: ``python -m truck_lanes.run agent=… net=… env=… seed=…``."""

    agent: AgentConfig = field(default_factory=AgentConfig)
    net: NetConfig = field(default_factory=NetConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    seed: int = 0
    """Seed of the network initialisation, exploration and training traffic."""
    safety: str = "off"
    """Train under a safety layer (docs/safety.md): ``off``, ``on`` (the lookahead shield:
    shielded learning) or ``rules`` (the rule layer). A stored ``false``/``true`` of a run
    made before the modes existed reads as ``off``/``rules``."""
    resume: bool = False
    """Continue the run in the run directory from its last checkpoint and replay buffer."""
    experiment_name: str = "default"
    """Names multirun sweep folders: multirun/<experiment_name>/…."""
    device: str = "cpu"
    """Torch device: cpu, cuda or cuda:<n> (one that this torch cannot use fails at start)."""
    torch_threads: int = 1
    """Torch intra-op threads; 1 is fastest for these small nets (docs/training.md,
    "Facts measured on the development machine")."""
    flush_denormal: bool = True
    """Flush subnormal floats to zero (RMSProp's averages decay into them;
    docs/training.md, "Facts measured on the development machine")."""
    progress_interval_s: float = 30.0
    """Seconds between progress lines."""
    verbose: int = 0
    """SB3 verbosity."""

    def __post_init__(self) -> None:
        _positive("torch_threads", self.torch_threads)
        _positive("progress_interval_s", self.progress_interval_s)
        _positive("seed", self.seed, zero_ok=True)
        legacy = {"False": "off", "false": "off", "True": "rules", "true": "rules"}
        self.safety = legacy.get(str(self.safety), str(self.safety))
        check_choice("safety", self.safety, SAFETY_MODES)
        if self.env.name == "crossing":
            if self.agent.name != "agent2":
                raise ParamError(
                    f"agent={self.agent.name} is not allowed with env=crossing: choose agent2 "
                    "(the crossing has Agent2's longitudinal actions only)"
                )
            if self.safety != "off":
                raise ParamError(
                    "safety=on is not available for env=crossing: the safety layer's checks are "
                    "the highway's and the overtaking case's (docs/safety.md)"
                )
        if self.algo.name == "ensemble" and self.replay.name != "uniform":
            raise ParamError(
                f"replay={self.replay.name!r} with algo=ensemble: the ensemble's members sample "
                "uniformly from their masks; choose replay=uniform"
            )


# --------------------------------------------------------------------------- differences


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; lists and scalars are leaves."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out.update(flatten(value, name + "."))
        else:
            out[name] = dict(value) if isinstance(value, Mapping) else value
    return out


def config_differences(
    old: Mapping[str, Any],
    new: Mapping[str, Any],
    defaults: Mapping[str, Any],
    ignore: tuple[str, ...] = (),
) -> list[str]:
    """``key: old -> new`` for each flattened key whose value differs.

    A key missing on one side takes its value from ``defaults`` (so a config written before a
    field existed matches one that leaves the field at its default). Keys equal to an entry
    of ``ignore``, or below one, are not compared.
    """
    a, b, d = flatten(old), flatten(new), flatten(defaults)
    out = []
    for key in sorted(set(a) | set(b)):
        if any(key == i or key.startswith(i + ".") for i in ignore):
            continue
        va, vb = a.get(key, d.get(key)), b.get(key, d.get(key))
        if isinstance(va, int | float) and isinstance(vb, int | float):
            if float(va) == float(vb):
                continue
        elif va == vb:
            continue
        out.append(f"{key}: {va!r} -> {vb!r}")
    return out
