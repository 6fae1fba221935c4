"""Typed configs of the learners, the registry of algorithms, and the paper's values of
their hyperparameters on each game (its §5 and appendix)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from stackarena.agents.solvers import SOLVERS
from stackarena.envs import spec as env_spec
from stackarena.platform.core.errors import ConfigError

if TYPE_CHECKING:
    from stackarena.agents.protocols import CollectorClass, Learner

# The activations `agents.networks` builds (kept here so that checking a config imports
# no torch; a test holds the two lists equal).
ACTIVATION_NAMES = ("silu", "tanh", "elu", "softplus", "relu")
CRITIC_LOSSES = ("mse", "huber")  # the critic's TD losses
CRITIC_HEADS = ("linear", "bounded")  # the critic's output maps (`networks.bounded`)
LAM_UNITS = ("mean", "sum")  # the follower losses λ may be read on (`MADDPGConfig.lam_unit`)


def _check_activation(name: str, value: object) -> None:
    if value not in ACTIVATION_NAMES:
        raise ConfigError(
            f"{name} must be one of {', '.join(ACTIVATION_NAMES)}, got {value!r}", field=name
        )


class AlgorithmConfig:
    """What every algorithm's config is: a frozen dataclass (the subclass) with at least
    these fields, registered with its algorithms in `ALGORITHM_SPECS`. The fields are the
    subclass's own (their order is each config's stored order); this class adds what the
    platform asks of every config."""

    __dataclass_fields__: ClassVar[dict[str, Any]]  # a dataclass, as `fields` asks
    algo: str  # the algorithm's registered name
    leader: int | None  # the leading player of a Stackelberg algorithm, else None
    steps: int  # env steps of training
    hidden: tuple[int, ...]  # hidden layer sizes
    activation: str  # the actors' activation
    seed: int  # seed of networks, sampling and the env
    checkpoint_every: int  # env steps between checkpoints
    device: str  # torch device
    env_options: dict[str, Any]  # arguments of the game

    @property
    def stackelberg(self) -> bool:
        """A leader and a follower (what the registry says of `algo`)."""
        return algorithm(self.algo).stackelberg

    def replace(self, **changes: Any) -> Any:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["hidden"] = list(self.hidden)
        return out

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Any:
        values = dict(values)
        if "hidden" in values:
            values["hidden"] = tuple(values["hidden"])
        return cls(**values)

    def check_for_game(self, reward_bound: float | None) -> None:
        """Raise ConfigError for a field this game cannot take; `reward_bound` is the
        game's bound on |per-step reward| (its `EnvSpec`; None: unbounded). The learner
        and the sweep's grid (before it stores anything) both call it."""


def _check_algo(config: AlgorithmConfig, family: type) -> None:
    """`config.algo` is a registered algorithm whose config class is this one's."""
    known = [n for n, s in ALGORITHM_SPECS.items() if issubclass(s.config, family)]
    spec = ALGORITHM_SPECS.get(config.algo)
    if spec is None or not isinstance(config, spec.config):
        raise ConfigError(f"unknown algo {config.algo!r}; known: {', '.join(known)}", field="algo")
    if spec.stackelberg and config.leader not in (0, 1):
        raise ConfigError(
            f"{config.algo} needs leader 0 or 1, got {config.leader!r}", field="leader"
        )
    if not spec.stackelberg and config.leader is not None:
        leading = [n for n in known if ALGORITHM_SPECS[n].stackelberg]
        raise ConfigError(
            f"{config.algo} has no leader; use algo {' or '.join(leading)}", field="leader"
        )


NEUTRAL = "key_neutral"  # the field metadata `since` writes


def since(default: Any) -> Any:
    """A config field added after runs were first keyed by their config: at `default`
    (which must be the behaviour of the releases before it) a run's key leaves it out, so
    that the runs those releases stored keep their keys. Every field a config class gains
    is declared so; the committed stores' test (`tests/test_store.py`) fails otherwise."""
    return field(default=default, metadata={NEUTRAL: default})


@dataclass(frozen=True)
class PPOConfig(AlgorithmConfig):
    """PPO and ST-PPO (Spinning Up's defaults)."""

    algo: str = "ppo"  # "ppo" or "st-ppo" (the follower takes k× the leader's policy steps)
    leader: int | None = None  # ST-PPO's leader: 0 or 1
    k: int = 10  # ST-PPO: follower policy steps per leader policy step
    steps: int = 100_000  # env steps of training
    rollout_steps: int = 4000  # env steps per epoch (one batch)
    pi_iters: int = 80  # policy steps per batch (ST-PPO: the follower's; the leader's is ÷k)
    v_iters: int = 80  # value steps per batch
    lr: float = 3e-4  # policy Adam step size
    v_lr: float = 1e-3  # value Adam step size
    gamma: float = 0.99  # discount
    lam_gae: float = 0.97  # GAE λ
    clip: float = 0.2  # PPO clip ratio
    hidden: tuple[int, ...] = (64, 64)  # hidden units of policies and value nets
    activation: str = "tanh"  # activation of both
    init_log_std: float = -0.5  # initial log standard deviation of the actions
    seed: int = 0  # seed of networks, sampling and the env
    checkpoint_every: int = 10_000  # env steps between checkpoints (at epoch ends)
    device: str = "cpu"  # torch device
    env_options: dict[str, Any] = field(default_factory=dict)  # arguments of the game

    def __post_init__(self) -> None:
        _check_algo(self, PPOConfig)
        for name in ["steps", "rollout_steps", "pi_iters", "v_iters", "k"]:
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be an integer ≥ 1, got {value!r}", field=name)
        for name in ["lr", "v_lr", "gamma", "lam_gae", "clip"]:
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ConfigError(f"{name} must be a finite number ≥ 0, got {value!r}", field=name)
        _check_activation("activation", self.activation)
        if not self.hidden or any(not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ConfigError(
                f"hidden must be positive layer sizes, got {self.hidden!r}", field="hidden"
            )

    def policy_iters(self) -> tuple[int, int]:
        """Policy steps per batch of player 0 and player 1."""
        if not self.stackelberg:
            return self.pi_iters, self.pi_iters
        leader = max(1, self.pi_iters // self.k)
        follower = leader * self.k
        return (leader, follower) if self.leader == 0 else (follower, leader)


@dataclass(frozen=True)
class MADDPGConfig(AlgorithmConfig):
    """MADDPG and ST-MADDPG: the same learner, with or without the Stackelberg term."""

    algo: str = "maddpg"  # "maddpg" (plain gradients) or "st-maddpg" (leader's total derivative)
    leader: int | None = None  # ST-MADDPG's leader: 0 (player_0) or 1 (player_1)
    lam: float = 1.0  # λ, regularization of the follower's Hessian in the implicit map
    # the follower loss λ is read on: "mean" (the learner's loss, a batch mean: the leader
    # solves (H + λI) x = b) or "sum" (the batch-summed loss: (B·H + λI) x = B·b, the same
    # x as (H + (λ/B) I) x = b, which is what the learner solves; `update/lam_eff` logs it)
    lam_unit: str = since("mean")
    # solver of the leader's system (agents.solvers: cg-reference, the paper's CG; cg, CG
    # with a non-positive-curvature stop; minres, damped, gauss-newton)
    solver: str = since("cg")
    cg_iters: int = 5  # the solver's budget of Hessian-vector products per leader update
    cg_tol: float = 1e-10  # the solver stops early when its residual is ≤ cg_tol·‖b‖
    # measure the solve's residuals every N leader updates (0: never)
    residual_every: int = since(10)
    # how the leader's total derivative is computed: "fast" (the hand-written MLP passes)
    # or "reference" (autograd's double backward, for any differentiable networks)
    stackelberg_backend: str = since("fast")
    steps: int = 100_000  # env steps of training
    warmup_steps: int = 10_000  # uniform random actions for the first steps
    update_after: int = 1_000  # env steps before the first update
    batch_size: int = 100  # replay batch per update
    buffer_size: int = 1_000_000  # replay capacity (transitions)
    lr: float = 1e-3  # Adam step size of the actors
    critic_lr: float | None = None  # Adam step size of the critic (None: lr)
    target_clip: bool = since(False)  # clip TD targets to ±r_max/(1−γ), the game's return bound
    critic_loss: str = since("mse")  # TD loss: "mse" or "huber" (Huber, δ = 1)
    critic_grad_clip: float = since(0.0)  # max norm of each member's critic gradient (0: none)
    # the critic's output: "linear" (the paper's, Q = MLP) or "bounded" (Q = R·tanh(MLP/R),
    # R = r_max/(1−γ) the game's return bound: no Q can leave it; needs a reward bound)
    critic_head: str = since("linear")
    gamma: float = 0.99  # discount
    tau: float = 0.005  # Polyak rate of the target networks (0.995 averaging)
    hidden: tuple[int, ...] = (256, 256)  # hidden units of actors and critic
    activation: str = "relu"  # actors' activation
    critic_activation: str = "silu"  # critic's activation; must be smooth for ST-MADDPG
    noise: float = 0.1  # Gaussian exploration noise, a fraction of the action limit
    seed: int = 0  # seed of networks, exploration, replay sampling and the env
    checkpoint_every: int = 10_000  # env steps between checkpoints (0: only at the end)
    log_every: int = 1_000  # env steps between averaged update metrics
    device: str = "cpu"  # torch device: cpu or cuda
    train_only: int | None = None  # best response: update this player's actor, freeze the other
    init: str = ""  # actors file (relative to the run root) both players start from
    init_sha256: str = ""  # its sha256, checked on load
    env_options: dict[str, Any] = field(default_factory=dict)  # arguments of the game

    def __post_init__(self) -> None:
        check_config(self)

    @property
    def lam_mean(self) -> float:
        """λ as the learner applies it, on the batch-mean follower loss: λ itself, or
        λ/B where `lam_unit` reads λ on the batch-summed loss."""
        return self.lam / self.batch_size if self.lam_unit == "sum" else self.lam

    def check_for_game(self, reward_bound: float | None) -> None:
        bound = return_bound(reward_bound, self.gamma)
        if self.critic_head == "bounded" and not math.isfinite(bound):
            raise ConfigError(
                "critic_head=bounded: this game declares no reward bound (or gamma ≥ 1), so "
                "no return bound to keep Q inside (use critic_head=linear)",
                field="critic_head",
            )


def return_bound(reward_bound: float | None, gamma: float) -> float:
    """The bound of every discounted return, r_max/(1−γ) (inf where the game declares no
    per-step reward bound or γ = 1)."""
    return math.inf if reward_bound is None or gamma >= 1 else reward_bound / (1.0 - gamma)


def check_config(c: MADDPGConfig) -> None:
    """Raise ConfigError (a ValueError) with one clear sentence for the first bad field."""
    _check_algo(c, MADDPGConfig)
    positive_ints = ["steps", "batch_size", "buffer_size", "log_every"]
    non_negative_ints = [
        "cg_iters", "warmup_steps", "update_after", "checkpoint_every", "residual_every",
    ]  # fmt: skip
    for name in positive_ints + non_negative_ints:
        value = getattr(c, name)
        low = 1 if name in positive_ints else 0
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise ConfigError(f"{name} must be an integer ≥ {low}, got {value!r}", field=name)
    for name in ["lam", "cg_tol", "lr", "gamma", "tau", "noise", "critic_grad_clip"]:
        value = getattr(c, name)
        if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise ConfigError(f"{name} must be a finite number ≥ 0, got {value!r}", field=name)
    if c.train_only not in (None, 0, 1):
        raise ConfigError(
            f"train_only must be 0, 1 or None, got {c.train_only!r}", field="train_only"
        )
    if c.critic_lr is not None and (not math.isfinite(c.critic_lr) or c.critic_lr < 0):
        raise ConfigError(
            f"critic_lr must be a finite number ≥ 0, got {c.critic_lr!r}", field="critic_lr"
        )
    if not 0 < c.tau <= 1 or not 0 <= c.gamma <= 1:
        raise ConfigError("tau must lie in (0, 1] and gamma in [0, 1]", field="tau")
    if not c.hidden or any(not isinstance(h, int) or h < 1 for h in c.hidden):
        raise ConfigError(f"hidden must be positive layer sizes, got {c.hidden!r}", field="hidden")
    _check_activation("activation", c.activation)
    _check_activation("critic_activation", c.critic_activation)
    if c.stackelberg_backend not in ("fast", "reference"):
        raise ConfigError(
            f"stackelberg_backend must be fast or reference, got {c.stackelberg_backend!r}",
            field="stackelberg_backend",
        )
    if c.solver not in SOLVERS:
        raise ConfigError(
            f"solver must be one of {', '.join(SOLVERS)}, got {c.solver!r}", field="solver"
        )
    if c.lam_unit not in LAM_UNITS:
        raise ConfigError(
            f"lam_unit must be one of {', '.join(LAM_UNITS)}, got {c.lam_unit!r}",
            field="lam_unit",
        )
    if c.critic_loss not in CRITIC_LOSSES:
        raise ConfigError(
            f"critic_loss must be one of {', '.join(CRITIC_LOSSES)}, got {c.critic_loss!r}",
            field="critic_loss",
        )
    if c.critic_head not in CRITIC_HEADS:
        raise ConfigError(
            f"critic_head must be one of {', '.join(CRITIC_HEADS)}, got {c.critic_head!r}",
            field="critic_head",
        )
    if not isinstance(c.target_clip, bool):
        raise ConfigError(
            f"target_clip must be true or false, got {c.target_clip!r}", field="target_clip"
        )
    if c.init and (Path(c.init).is_absolute() or ".." in Path(c.init).parts):
        raise ConfigError(f"init must be a file under the run root, got {c.init!r}", field="init")


@dataclass(frozen=True, kw_only=True)
class AlgorithmSpec:
    """Everything the rest of StackArena needs to know about one algorithm: a new
    algorithm is its config class (an `AlgorithmConfig`), its learner and collector (the
    `agents.protocols` they keep) and one entry in `ALGORITHM_SPECS`."""

    name: str
    config: type[AlgorithmConfig]  # its typed config
    stackelberg: bool  # a leader and a follower (the grid's `leader` axis applies)
    axes: tuple[str, ...]  # the grid axes its settings span: "leader", "lam"
    baseline: str  # the plain algorithm its settings are compared with first
    starts_from_pair: bool  # whether a pre-trained pair (`--init`) can start it
    # "module:Class"es, imported when first used: the learner, built by `for_game(configs,
    # spec)`, and the collector that feeds it, built as (configs, envs, learner, spec,
    # episodes, rngs); the training loop (`agents/train.py`) is the same for every algorithm
    learner: str = "stackarena.agents.maddpg:MADDPG"
    collector: str = "stackarena.agents.collectors:ReplayCollector"  # a replay buffer
    # config fields its learner never reads: a grid axis over one does not multiply its
    # settings (MADDPG has no Stackelberg solve)
    ignores: tuple[str, ...] = ()
    # the paper's values of its config fields on each game (by env id), over the config
    # class's defaults: what `default_config` resolves and `platform config` calls "game"
    on_games: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)


# The paper's MADDPG and ST-MADDPG hyperparameters per game (its appendix): λ is the value a
# config takes alone (a sweep's default λ grid is the game's `lambdas`); fencing's are
# its co-evolution's.
MADDPG_ON_GAMES: dict[str, dict[str, Any]] = {
    "CompetitiveCartpoles-v0": {"lr": 1e-3, "lam": 1.0},
    "HopperAdversary-v0": {"lr": 8e-5, "lam": 5000.0},
    "Fencing-v0": {"lr": 8e-5, "batch_size": 1024, "lam": 500.0},
}
# the fields of the leader's Stackelberg solve (`lam` is a grid axis of its own)
STACKELBERG_SOLVE = (
    "lam_unit", "solver", "cg_iters", "cg_tol", "residual_every", "stackelberg_backend",
)  # fmt: skip
PPO_PARTS: dict[str, Any] = {
    "learner": "stackarena.agents.ppo:PPO",
    "collector": "stackarena.agents.collectors:RolloutCollector",
}
ALGORITHM_SPECS: dict[str, AlgorithmSpec] = {
    spec.name: spec
    for spec in [
        AlgorithmSpec(
            name="maddpg", config=MADDPGConfig, stackelberg=False, axes=(), baseline="maddpg",
            starts_from_pair=True, ignores=STACKELBERG_SOLVE,
            on_games=MADDPG_ON_GAMES,
        ),
        AlgorithmSpec(
            name="st-maddpg", config=MADDPGConfig, stackelberg=True, axes=("leader", "lam"),
            baseline="maddpg", starts_from_pair=True,
            on_games=MADDPG_ON_GAMES,
        ),
        AlgorithmSpec(
            name="ppo", config=PPOConfig, stackelberg=False, axes=(), baseline="ppo",
            starts_from_pair=False, **PPO_PARTS,
        ),
        # no λ: the follower's k× policy steps approximate the leader's best response
        AlgorithmSpec(
            name="st-ppo", config=PPOConfig, stackelberg=True, axes=("leader",), baseline="ppo",
            starts_from_pair=False, **PPO_PARTS,
        ),
    ]
}  # fmt: skip
Config = AlgorithmConfig


@dataclass(frozen=True)
class BestResponseSpec:
    """How a best response trains (one player learns, the other stays frozen): its
    algorithm, named here once, and the values it sets over the game's defaults."""

    algo: str
    values: Mapping[str, Any]


# The paper's pre-training stages (its appendix): 10⁴ uniform random steps, lr 8e-4,
# batch 100; and best responses against a trained agent (`platform exploit`): the same,
# without the random warm-up, since both players start from a trained pair.
PRETRAIN_RESPONSE = BestResponseSpec(
    "maddpg", {"lr": 8e-4, "batch_size": 100, "warmup_steps": 10_000}
)
EXPLOIT_RESPONSE = BestResponseSpec(
    PRETRAIN_RESPONSE.algo, {**PRETRAIN_RESPONSE.values, "warmup_steps": 0}
)


# What the registry holds, read from it when asked (an entry added at run time counts).
def algorithms() -> tuple[str, ...]:
    """Every registered algorithm's name."""
    return tuple(ALGORITHM_SPECS)


def baselines() -> tuple[str, ...]:
    """The plain algorithms the others are compared with, in registry order."""
    return tuple(dict.fromkeys(s.baseline for s in ALGORITHM_SPECS.values()))


def config_fields() -> set[str]:
    """Every field of every registered algorithm's config."""
    return {f.name for s in ALGORITHM_SPECS.values() for f in fields(s.config)}


def algorithm(name: str) -> AlgorithmSpec:
    try:
        return ALGORITHM_SPECS[name]
    except KeyError:
        raise ConfigError(
            f"unknown algorithm {name!r}; known: {', '.join(algorithms())}", field="algo"
        ) from None


def _imported(path: str) -> Any:
    import importlib

    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


def learner_class(algo: str) -> type[Learner]:
    """The learner class of `algo` (imported when first asked for: it imports torch)."""
    return _imported(algorithm(algo).learner)


def collector_class(algo: str) -> CollectorClass:
    """The class that collects `algo`'s training batches (a replay buffer, rollouts)."""
    return _imported(algorithm(algo).collector)


def config_class(algo: str) -> type[AlgorithmConfig]:
    return algorithm(algo).config


# What may differ between the runs that train together as one population (one process,
# stacked networks): each run's seed and the pre-trained pair it starts from.
MEMBER_FIELDS = ("seed", "init", "init_sha256")


def population_key(config: dict[str, Any]) -> dict[str, Any]:
    """A stored config without the fields its population's members may differ in: runs
    whose keys are equal can train as one population."""
    return {k: v for k, v in config.items() if k not in MEMBER_FIELDS}


def key_neutral(config: type[AlgorithmConfig]) -> dict[str, Any]:
    """The fields of `config` declared with `since`, each at the value that a run's key
    leaves it out at."""
    return {f.name: f.metadata[NEUTRAL] for f in fields(config) if NEUTRAL in f.metadata}


def default_config(env_id: str, algo: str = "maddpg", **overrides: Any) -> Any:
    """The paper's config of `algo` on `env_id` (its registry entry's `on_games` values
    for that game over the config class's defaults), with `overrides` applied.

    `overrides` may name fields of either config class; each config takes its own.
    """
    a = algorithm(algo)
    own = {f.name for f in fields(a.config)}
    values: dict[str, Any] = {"algo": algo, **a.on_games.get(env_spec(env_id).id, {})}
    if a.stackelberg:
        values["leader"] = 0
    values.update({k: v for k, v in overrides.items() if k in own})
    return a.config(**values)


def config_from_dict(values: dict[str, Any]) -> Any:
    """A stored config (`to_dict`) back as its dataclass."""
    cls = algorithm(values.get("algo", "maddpg")).config
    return cls(**{**values, "hidden": tuple(values["hidden"])})


def config_sources(
    env_id: str, algo: str, layers: list[tuple[str, dict[str, Any]]]
) -> list[tuple[str, Any, str]]:
    """Every field of `algo`'s config on `env_id` as a sweep would resolve it, with
    where its value comes from: "default" (the config class), "game" (the paper's values
    on this game: the registry entry's `on_games`) or the name of each of `layers`
    ((source, values), applied in order: a study's `set`, then `--set`). The result is
    checked as a config is."""
    a = algorithm(algo)
    source = {f.name: "default" for f in fields(a.config)}
    values: dict[str, Any] = {}
    for name in a.on_games.get(env_spec(env_id).id, {}):
        source[name] = "game"
    for label, given in layers:
        for name, value in given.items():
            if name in source:
                source[name], values[name] = label, value
    config = default_config(env_id, algo, **values)
    return [(f.name, getattr(config, f.name), source[f.name]) for f in fields(a.config)]
