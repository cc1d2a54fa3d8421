"""The settings of a training run: one dataclass, the single source of defaults.

Its defaults are the ``default`` preset, tuned to learn Pendulum-v1 fast. The
``thesis`` preset changes what the thesis fixes (chapter 5.2 and
../shared/thesis/reference.json) and takes the rest from the papers it builds
on; :data:`PRESETS` lists every change with its source.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import itertools
import math
import numbers
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, TypeVar, get_args

__all__ = ["PARTS", "PRESETS", "Config", "ConfigError", "Part", "Setting", "check_setting", "preset", "settings"]

Algorithm = Literal["ddpg", "pe-ddpg", "td3", "pe-td3"]
Prioritization = Literal["proportional", "rank", "lap", "pal"]
CriticLoss = Literal["mse", "huber", "pal"]
NoiseKind = Literal["ou", "gaussian"]
WeightNormalization = Literal["buffer", "batch"]
FinalLayerInit = Literal["lillicrap", "fan_in"]
Device = Literal["cpu", "cuda"]
RealtimeLearner = Literal["async", "sequential"]


class ConfigError(ValueError):
    """A setting that cannot work, with the reason."""


@dataclass(frozen=True)
class Part:
    """A part of a run, which each setting belongs to: ``--list-settings`` and the docs group the settings by it,
    and the resume check and :meth:`Config.computed_differences` read what it says about them."""

    key: str
    title: str
    computes: bool = True
    """False: its settings change what a run writes, not what it computes."""
    resumable: bool = False
    """Whether its settings may differ between a checkpoint and the run that resumes it."""
    switch: str | None = None
    """The setting that turns the part on (None: the part is always on); the others are read only when it is set."""
    only_for: Callable[[Config], bool] | None = None
    """Whether a run with these settings reads the part's settings at all (None: whenever the part is on)."""

    def read_by(self, config: Config) -> bool:
        """Whether a run with ``config`` reads this part's settings (its switch is always read)."""
        if self.switch is not None and getattr(config, self.switch) is None:
            return False
        return self.only_for is None or self.only_for(config)


RUN = Part("run", "The run: algorithm, task, seed and budget")
NETWORKS = Part("networks", "The networks")
LEARNER = Part("learner", "The learner's updates")
TD3 = Part("td3", "TD3's learner (read by td3 and pe-td3 only)", only_for=lambda config: config.twin_delayed)
REPLAY = Part("replay", "Replay")
PRIORITIZATION = Part("prioritization", "Prioritized replay (read by the pe- algorithms only)",
                      only_for=lambda config: config.algo.startswith("pe-"))
EXPLORATION = Part("exploration", "Exploration")
COMPUTE = Part("compute", "Computation")
OUTPUTS = Part("outputs", "Outputs: what a run writes, not what it computes", computes=False, resumable=True)
REALTIME = Part("realtime", "Real time (with realtime set)", switch="realtime")
DISTRIBUTED = Part("distributed", "Ape-X on Ray (with actors set)", switch="actors")
PARTS = (RUN, NETWORKS, LEARNER, TD3, REPLAY, PRIORITIZATION, EXPLORATION, COMPUTE, OUTPUTS, REALTIME, DISTRIBUTED)

_T = TypeVar("_T")
Rule = Callable[[str, Any], None]


def setting(default: _T, part: Part, *, check: Rule | None = None, resumable: bool | None = None) -> _T:
    """A field of :class:`Config`: its default, its part, the rule its value must meet (checked when it is not
    None), and whether it may change on resume (default: as its part)."""
    metadata = {"part": part, "check": check, "resumable": part.resumable if resumable is None else resumable}
    return dataclasses.field(default=default, metadata=metadata)


def check_positive(name: str, value: float) -> None:
    """ConfigError unless ``value`` is a finite number above 0 (a count, a rate, a timeout)."""
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be positive, got {value!r}")


def check_non_negative(name: str, value: float) -> None:
    """ConfigError unless ``value`` is a finite number >= 0 (a scale, a decay, an exponent)."""
    if not (math.isfinite(value) and value >= 0.0):
        raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")


def check_unit_interval(name: str, value: float) -> None:
    """ConfigError unless ``value`` is in [0, 1] (a discount, an exponent)."""
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"{name} must be in [0.0, 1.0], got {value!r}")


def positive_finite(value: Any, name: str, unit: str = "") -> float:
    """``value`` as a float if it is a finite real number above 0 (a bool is not one); ConfigError otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 < float(value) < math.inf:
        raise ConfigError(f"{name} must be a finite number{' of ' + unit if unit else ''} above 0, got {value!r}")
    return float(value)


def _check_seconds(name: str, value: float) -> None:
    positive_finite(value, name, "seconds")


def _check_seed(name: str, value: int) -> None:
    if not 0 <= value < 2**63:  # torch.manual_seed takes a 64-bit signed integer
        raise ConfigError(f"{name} must be in [0, 2**63), got {value}")


def _check_hidden_sizes(name: str, value: tuple[int, ...]) -> None:
    if len(value) != 2:
        raise ConfigError(f"{name} needs two layer sizes, got {value!r}")
    for size in value:
        check_positive(name, size)


def _check_action_layer(name: str, value: int) -> None:
    if value not in (1, 2):
        raise ConfigError(f"{name} must be 1 or 2, got {value!r}")


def _check_tau(name: str, value: float) -> None:
    check_unit_interval(name, value)
    if value == 0.0:
        raise ConfigError(f"{name} must be positive: with tau = 0 the targets never learn")


def _check_learner_prefetch(name: str, value: int) -> None:
    if value < 0:
        raise ConfigError(f"{name} must be >= 0, got {value}")


def _check_noise_spread(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 1.0):
        raise ConfigError(f"{name} must be a finite number >= 1, got {value!r}")


@dataclass(frozen=True)
class Config:
    """Everything a training run depends on; the defaults are the ``default`` preset.

    Each setting belongs to a :class:`Part` (``pe-ddpg train --list-settings`` lists them by part) and is checked
    here, once: a Config that exists holds settings that can work together.
    """

    algo: Algorithm = setting("pe-ddpg", RUN)
    """``ddpg`` (uniform replay), ``pe-ddpg`` (prioritized replay with importance weights, the thesis's Algorithm 1),
    or ``td3`` and ``pe-td3``, the same with TD3's learner (twin critics, delayed actor, target smoothing)."""

    env_id: str = setting("Pendulum-v1", RUN)
    """A gymnasium task id, with Box observations and a bounded Box action space."""

    seed: int = setting(0, RUN, check=_check_seed)
    """Seeds torch, the task, the exploration noise and the replay buffer (one seed, one run); in [0, 2**63)."""

    episodes: int = setting(100, RUN, check=check_positive, resumable=True)
    """Training episodes, >= 1: the run's budget unless ``steps`` is set."""

    steps: int | None = setting(None, RUN, check=check_positive, resumable=True)
    """The budget in environment steps instead, >= 1, cutting the last episode (for tasks whose episodes end early,
    such as Hopper, where episodes would give unequal experience); beta anneals over it. None: ``episodes``."""

    max_episode_steps: int | None = setting(None, RUN, check=check_positive)
    """Steps after which an episode is truncated, >= 1; None keeps the task's own limit (200 on Pendulum-v1)."""

    hidden_sizes: tuple[int, int] = setting((400, 300), NETWORKS, check=_check_hidden_sizes)
    """Units of the two hidden layers of actor and critic, each >= 1 (Lillicrap et al., 2016)."""

    critic_action_layer: int = setting(2, NETWORKS, check=_check_action_layer)
    """The critic's layer the action enters: 2, beside the first hidden layer's output (Lillicrap et al.'s DDPG, the
    thesis), or 1, with the observation (Fujimoto et al.'s TD3)."""

    final_layer_init: FinalLayerInit = setting("lillicrap", NETWORKS)
    """The output layers' start: ``lillicrap``, uniform in +-3e-3, so that the first actions and Q-values are near 0;
    or ``fan_in``, uniform in +-1/sqrt(fan-in), PyTorch's default (TD3's reference code, Stable-Baselines3)."""

    actor_lr: float = setting(1e-3, LEARNER, check=check_positive)
    """Adam's learning rate for the actor, > 0."""

    critic_lr: float = setting(1e-3, LEARNER, check=check_positive)
    """Adam's learning rate for the critic, > 0."""

    critic_weight_decay: float = setting(0.0, LEARNER, check=check_non_negative)
    """The critic's L2 weight decay (Adam's weight_decay), >= 0."""

    gamma: float = setting(0.99, LEARNER, check=check_unit_interval)
    """The discount factor, in [0, 1]."""

    n_step: int = setting(1, LEARNER, check=check_positive)
    """Rewards summed into each stored transition, >= 1, the target bootstrapping with gamma^k after k of them
    (pe_ddpg.nstep; an episode's end cuts the sum). 1: the one-step target of DDPG, TD3 and the thesis."""

    tau: float = setting(5e-3, LEARNER, check=_check_tau)
    """Soft target update, in (0, 1]: target <- tau * online + (1 - tau) * target, after every actor update."""

    batch_size: int = setting(256, LEARNER, check=check_positive)
    """Transitions per minibatch (N of Algorithm 1), >= 1 and at most buffer_size."""

    replay_period: int = setting(1, LEARNER, check=check_positive)
    """K of Algorithm 1: one minibatch update every K environment steps, >= 1."""

    learning_starts: int = setting(1000, LEARNER)
    """The step at which updates begin, >= 0 and at least n_step (the buffer must hold a transition)."""

    policy_delay: int = setting(2, TD3, check=check_positive)
    """Critic updates per update of the actor and the targets, >= 1 (DDPG: every one)."""

    target_noise: float = setting(0.2, TD3, check=check_non_negative)
    """Standard deviation of the Gaussian noise added to the target action, >= 0, in action units ([-1, 1])."""

    target_noise_clip: float = setting(0.5, TD3, check=check_non_negative)
    """That noise is clipped to [-target_noise_clip, target_noise_clip], >= 0."""

    buffer_size: int = setting(1_000_000, REPLAY, check=check_positive)
    """Replay capacity Z in transitions, >= 1; once full, each new transition overwrites the oldest."""

    beta_start: float = setting(0.4, REPLAY, check=check_unit_interval)
    """Importance-sampling exponent at the start, in [0, 1], annealed linearly to 1 at the last step (Schaul et al.,
    2016); recorded in episodes.csv whatever the replay."""

    prioritization: Prioritization = setting("proportional", PRIORITIZATION)
    """``proportional`` (Schaul et al., 2016; the thesis), ``rank`` (by the rank of ``|delta|``), ``lap`` or ``pal``
    (Fujimoto et al., 2020: LAP's priorities and Huber loss, PAL's uniform sampling): docs/guide/learners.md."""

    alpha: float = setting(0.6, PRIORITIZATION, check=check_non_negative)
    """Prioritization exponent, >= 0: ``P(i)`` in proportion to ``(|delta_i| + eps) ** alpha``; 0 is uniform. 0.6
    is Schaul et al.'s for proportional replay; ``pe-ddpg study`` sets each variant's published value."""

    priority_eps: float = setting(1e-6, PRIORITIZATION, check=check_non_negative)
    """Added to ``|delta|`` so that no transition's priority is zero, >= 0."""

    weight_normalization: WeightNormalization = setting("buffer", PRIORITIZATION)
    """What scales the weights (N P(i))^-beta to at most 1: ``buffer``, their maximum over the whole buffer (Schaul
    et al.), or ``batch``, the minibatch's (the thesis can be read either way; docs/results/reproduction.md)."""

    random_steps: int = setting(1000, EXPLORATION)
    """Steps at the start of the run that act uniformly at random instead of by the policy, >= 0."""

    noise: NoiseKind = setting("gaussian", EXPLORATION)
    """Noise added to the policy's action: ``gaussian``, independent per step, or ``ou``, Ornstein-Uhlenbeck."""

    noise_sigma: float = setting(0.1, EXPLORATION, check=check_non_negative)
    """The noise's scale, >= 0, in units of half the action range (actions are rescaled to [-1, 1])."""

    noise_theta: float = setting(0.15, EXPLORATION, check=check_non_negative)
    """Mean reversion of the Ornstein-Uhlenbeck noise per step, >= 0."""

    torch_threads: int = setting(1, COMPUTE, check=check_positive)
    """Threads torch may use, >= 1; 1 is fastest for these small networks and keeps runs bit-reproducible."""

    flush_denormals: bool = setting(True, COMPUTE)
    """Flush subnormal floats to zero in torch's CPU kernels: Adam's moments of dead ReLU units decay into that range,
    where x86 CPUs compute far more slowly, and steps slow down after a few thousand (docs/guide/training.md)."""

    device: Device = setting("cpu", COMPUTE, resumable=True)
    """Where the learner's networks train: ``cpu``, or ``cuda`` (a CUDA build of torch and a GPU); acting always runs
    on the CPU."""

    checkpoint_seconds: float | None = setting(None, OUTPUTS, check=check_positive)
    """Seconds of wall time, > 0, after which the next episode's end also checkpoints (for long episodes or long
    runs); None: by checkpoint_every alone."""

    interrupt_grace: float = setting(20.0, OUTPUTS, check=check_non_negative)
    """Seconds, >= 0, a run stopped by SIGINT or SIGTERM may take to finish its episode before the checkpoint; with
    the writing, the default fits Slurm's 30 s before SIGKILL (docs/guide/lifecycle.md). 0: cut the episode at once."""

    checkpoint_every: int = setting(10, OUTPUTS, check=check_positive)
    """Episodes between checkpoints, >= 1; one is also written when the run ends or is stopped."""

    keep_checkpoints: int = setting(2, OUTPUTS, check=check_positive)
    """Checkpoints kept in the run folder, >= 1; older ones are deleted."""

    tensorboard: bool = setting(False, OUTPUTS)
    """Also write TensorBoard scalars (needs the ``tensorboard`` package)."""

    eval_every: int | None = setting(None, OUTPUTS, check=check_positive)
    """Environment steps between evaluations of the noiseless policy on a task of its own, and one at the end, into
    evaluations.csv (as TD3's and LAP's papers report); None: none. Training computes the same either way."""

    eval_episodes: int = setting(10, OUTPUTS, check=check_positive)
    """Episodes per evaluation, >= 1."""

    realtime: float | None = setting(None, REALTIME, check=_check_seconds)
    """Seconds per control period, > 0: the task becomes a plant stepping with wall time on the action in force
    (pe_ddpg.realtime), not bit-reproducible. None: Algorithm 1's loop, the task waiting for the agent."""

    realtime_learner: RealtimeLearner = setting("async", REALTIME)
    """``async``: a learner thread updates as fast as it can beside the control loop (Yuan & Mahmood, 2022);
    ``sequential``: Algorithm 1's updates inside the loop, each step waiting for its own (for comparison)."""

    rt_priority: int | None = setting(None, REALTIME, resumable=True)
    """SCHED_FIFO priority of the control loop's thread, 1 to 99 (Linux; the ``async`` learner); refused before the
    run starts where not permitted, never ignored. None: the process's own scheduling (docs/guide/realtime.md)."""

    rt_learner_priority: int | None = setting(None, REALTIME, resumable=True)
    """SCHED_FIFO priority of the learner's thread, below rt_priority, so that a preempted learner cannot hold the
    GIL the loop waits for; None: the learner at normal priority."""

    actors: int | None = setting(None, DISTRIBUTED, check=check_positive, resumable=True)
    """N >= 1: Ape-X on Ray (the ``ray`` extra), N rollout actors feeding prioritized replay shards that one learner
    samples (docs/guide/distributed.md). None: the single-process loop."""

    shards: int = setting(1, DISTRIBUTED, check=check_positive)
    """Replay shards (Ray actors) that buffer_size is split across, >= 1."""

    ray_address: str | None = setting(None, DISTRIBUTED, resumable=True)
    """The Ray cluster to join (``auto``, ``host:port`` or ``ray://host:port``); None starts a local one for the run,
    on the loopback address, and stops it at the end."""

    weight_sync_every: int = setting(100, DISTRIBUTED, check=check_positive, resumable=True)
    """Learner updates between copies of the networks to the actors, >= 1."""

    chunk_size: int = setting(50, DISTRIBUTED, check=check_positive, resumable=True)
    """Environment steps an actor takes per rollout call, >= 1; their transitions go to a shard in one insert."""

    samples_per_insert: float | None = setting(None, DISTRIBUTED, check=check_positive)
    """Transitions the learner samples per transition inserted, > 0, as Reverb's SampleToInsertRatio; None: the
    single-process loop's ratio, batch_size / replay_period."""

    ratio_tolerance: float | None = setting(1000.0, DISTRIBUTED, resumable=True)
    """Transitions the actors may run ahead of samples_per_insert before they wait, >= chunk_size (1000 learns as the
    single-process loop does: bench/results/distributed.md). None (--free-actors): they never wait, as in Ape-X."""

    learner_prefetch: int = setting(8, DISTRIBUTED, check=_check_learner_prefetch, resumable=True)
    """Batches a learner thread draws ahead, >= 0, in one call per shard, so that Ray's hop overlaps the updates; 8
    makes half the calls of 4 (bench/results/distributed.md). 0: each batch drawn when the update needs it."""

    actor_noise_spread: float = setting(2.0, DISTRIBUTED, check=_check_noise_spread)
    """Actor i of N explores with noise_sigma * spread ** (2 i / (N - 1) - 1), >= 1: each its own noise, as in Ape-X,
    geometrically from noise_sigma / spread to noise_sigma * spread. 1: all at noise_sigma."""

    remote_timeout: float = setting(60.0, DISTRIBUTED, check=check_positive, resumable=True)
    """Seconds a call to a Ray actor may take before it counts as failed, > 0."""

    startup_timeout: float = setting(300.0, DISTRIBUTED, check=check_positive, resumable=True)
    """Seconds the shards and actors may take to start (placed, their process started) before the run gives up,
    naming those not ready, > 0; on a busy cluster that can take minutes (docs/guide/distributed.md)."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            # Python's own types from here on (numpy's scalars do not go into config.json).
            value = check_setting(field.name, getattr(self, field.name))
            object.__setattr__(self, field.name, value)
        if self.random_steps < 0 or self.learning_starts < 0:
            raise ConfigError("random_steps and learning_starts must be >= 0")
        if self.n_step > 1 and self.learning_starts < self.n_step:
            raise ConfigError(f"learning_starts ({self.learning_starts}) must be at least n_step ({self.n_step}): "
                              "the first transition is stored after n_step steps")
        if self.batch_size > self.buffer_size:
            raise ConfigError(f"batch_size ({self.batch_size}) is larger than buffer_size ({self.buffer_size})")
        self._check_realtime()
        self._check_distributed()

    def _check_realtime(self) -> None:
        if self.realtime is None:
            for name, info in settings().items():
                if info.part is REALTIME and name != REALTIME.switch and getattr(self, name) != getattr(Config, name):
                    raise ConfigError(f"{name}: only for a real-time run; set realtime (--realtime PERIOD) too")
            return
        if self.actors is not None:
            raise ConfigError("realtime does not apply with actors: a real-time run drives one plant, with its "
                              "learner beside it in this process; drop --actors or --realtime")
        if self.rt_learner_priority is not None and self.rt_priority is None:
            raise ConfigError("rt_learner_priority: only with rt_priority (--rt-priority N), the control loop's")
        if self.rt_priority is not None:
            if not 1 <= self.rt_priority <= 99:
                raise ConfigError(f"rt_priority must be a SCHED_FIFO priority from 1 to 99, got {self.rt_priority}")
            if self.rt_learner_priority is not None and not 1 <= self.rt_learner_priority < self.rt_priority:
                raise ConfigError(f"rt_learner_priority must be from 1 to below rt_priority ({self.rt_priority}), "
                                  f"got {self.rt_learner_priority}: the control loop comes before its learner")
            if self.realtime_learner != "async":
                raise ConfigError("rt_priority runs the control loop at real-time priority beside a learner at "
                                  "normal priority; with realtime_learner='sequential' the updates would run at "
                                  "real-time priority too: drop one of them")

    def _check_distributed(self) -> None:
        if self.actors is None:
            changed = [name for name in ("shards", "ray_address", "ratio_tolerance")
                       if getattr(self, name) != getattr(Config, name)]
            if changed:
                raise ConfigError(f"{', '.join(changed)}: only for a distributed run; set actors too")
            return
        if self.prioritized and self.prioritization == "rank":
            raise ConfigError("prioritization=rank does not apply with actors yet: sampling several shards as one "
                              "buffer needs positions in the sampling distribution, which only the proportional "
                              "(and LAP) buffer provides")
        if self.steps is not None:
            raise ConfigError("steps (a budget of environment steps) does not apply with actors: a distributed run's "
                              "budget is its episodes, over all actors")
        if self.shards > self.buffer_size:
            raise ConfigError(f"shards ({self.shards}) is larger than buffer_size ({self.buffer_size})")
        if self.ratio_tolerance is not None and not (math.isfinite(self.ratio_tolerance)
                                                     and self.ratio_tolerance >= self.chunk_size):
            raise ConfigError(f"ratio_tolerance must be at least chunk_size ({self.chunk_size}) transitions, "
                              f"got {self.ratio_tolerance!r}: actors send whole chunks, so a smaller tolerance "
                              "would block them for good; raise ratio_tolerance (--ratio-tolerance), or let the "
                              "actors run freely (--free-actors)")
        if self.ray_address is not None and not self.ray_address.strip():
            raise ConfigError("ray_address must not be empty (None starts a local cluster)")

    @property
    def prioritized(self) -> bool:
        """Whether the replay samples by priority (PE- algorithms; PAL samples uniformly)."""
        return self.algo.startswith("pe-") and self.prioritization != "pal"

    @property
    def twin_delayed(self) -> bool:
        """Whether the learner is TD3's (twin critics, delayed actor, target smoothing)."""
        return self.algo in ("td3", "pe-td3")

    @property
    def critic_loss(self) -> CriticLoss:
        """The critic's loss: importance-weighted squared TD errors, LAP's Huber loss, or PAL's loss."""
        if self.algo.startswith("pe-") and self.prioritization == "lap":
            return "huber"
        if self.algo.startswith("pe-") and self.prioritization == "pal":
            return "pal"
        return "mse"

    def computes_the_same_as(self, other: Config) -> bool:
        """Whether a run with ``other`` computes exactly the episodes of a run with these settings.

        Settings that only change what is written (checkpoints, TensorBoard) never
        matter, and with uniform replay neither do the prioritization settings:
        every weight is 1 and priorities are ignored, so a DDPG run serves every
        alpha, eps and weight normalization (tests/test_study.py checks this).
        Likewise DDPG ignores TD3's settings, and a single-process run those of
        distributed runs.
        """
        return not self.computed_differences(other)

    def computed_differences(self, other: Config) -> list[str]:
        """The settings that make a run with ``other`` compute other episodes than one with these (see
        :meth:`computes_the_same_as`), in field order."""
        mine, theirs = self.to_dict(), other.to_dict()
        return [key for key, info in settings().items() if mine[key] != theirs[key] and info.part.computes
                and (key == info.part.switch or info.part.read_by(self))]

    def replace(self, **changes: Any) -> Config:
        """A copy with some settings changed (validated like the original)."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise ConfigError(f"unknown setting(s): {', '.join(unknown)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Config:
        """The inverse of to_dict (JSON turns tuples into lists; this turns them back), reading the config.json and
        checkpoints of earlier versions too."""
        values = dict(values)
        # strict_ratio (the setting's name in earlier versions, None by default: free actors) is ratio_tolerance,
        # whose default is a tolerance; a single-process run never read it, so there it takes the new default.
        if "strict_ratio" in values:
            strict_ratio = values.pop("strict_ratio")
            if values.get("actors") is not None:
                values["ratio_tolerance"] = strict_ratio
        if "hidden_sizes" in values:
            values["hidden_sizes"] = tuple(values["hidden_sizes"])
        return cls().replace(**values)

    @classmethod
    def field_docs(cls) -> dict[str, str]:
        """Each setting's docstring, read from this file's source."""
        return {name: info.doc for name, info in settings().items()}

    @classmethod
    def parse_setting(cls, assignment: str, option: str = "--set") -> tuple[str, Any]:
        """Parse ``key=value`` (as given to ``--set``) into the setting's own type; errors name ``option``."""
        key, separator, text = assignment.partition("=")
        key = key.strip().replace("-", "_")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if not separator or key not in fields:
            raise ConfigError(f"{option} expects key=value with a known key, got {assignment!r}")
        kind = _setting_type(key)
        text = text.strip()
        try:
            if key == "hidden_sizes":
                return key, tuple(int(part) for part in text.replace("x", ",").split(",") if part)
            if kind.optional and text.lower() in ("none", ""):
                return key, None
            if kind.base is bool:
                if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(text)
                return key, text.lower() in ("true", "1", "yes")
            if kind.base is int:
                return key, int(float(text)) if "e" in text.lower() else int(text)
            if kind.base is float:
                return key, float(text)
            return key, text
        except ValueError:
            raise ConfigError(f"{option} {key}: cannot read {text!r} as {kind.base.__name__}") from None


# Each setting's own rule (None: its type and choices say it all), read once from the fields.
_RULES: dict[str, Rule | None] = {field.name: field.metadata.get("check") for field in dataclasses.fields(Config)}


@dataclass(frozen=True)
class Setting:
    """One setting of :class:`Config`, as the docs and ``--list-settings`` show it."""

    name: str
    part: Part
    default: Any
    doc: str
    resumable: bool
    """Whether it may differ between a checkpoint and the run that resumes it: how long the run goes on, what it
    writes, or where and how fast it computes, not what it has computed."""


@functools.cache
def settings() -> dict[str, Setting]:
    """Every setting of :class:`Config`, in field order, with its part and its one- or two-line description."""
    docs = _field_docs(Config.__qualname__)
    undeclared = [field.name for field in dataclasses.fields(Config) if "part" not in field.metadata]
    if undeclared:
        raise TypeError(f"Config: declare {', '.join(undeclared)} with setting(default, PART)")
    return {field.name: Setting(field.name, field.metadata["part"], field.default, docs[field.name],
                                field.metadata["resumable"]) for field in dataclasses.fields(Config)}


def check_setting(name: str, value: Any) -> Any:
    """``value`` as setting ``name``'s Python type, after the checks that concern it alone (its type, its choices,
    its range); ConfigError naming the setting otherwise. Config runs it for every field, and so does a class that
    takes a setting's value directly (:class:`pe_ddpg.Agent`)."""
    value = _checked_value(name, value)
    kind = _setting_type(name)
    if value is not None and kind.choices and value not in kind.choices:
        raise ConfigError(f"{name} must be one of {', '.join(kind.choices)}; got {value!r}")
    rule = _RULES[name]
    if value is not None and rule is not None:
        rule(name, value)
    return value


def _checked_value(name: str, value: Any) -> Any:
    """``value`` as the setting's Python type (a whole number for an int, any real for a float, numpy's scalars
    included; a list or tuple of whole numbers for hidden_sizes); ConfigError if it is not one."""
    kind = _setting_type(name)
    if value is None and kind.optional:
        return None

    def whole(v: Any) -> bool:
        return isinstance(v, numbers.Integral) and not isinstance(v, bool)

    if kind.base is bool and isinstance(value, bool):
        return value
    if kind.base is int and whole(value):
        return int(value)
    if kind.base is float and isinstance(value, numbers.Real) and not isinstance(value, bool):
        return float(value)
    if kind.base is tuple and isinstance(value, list | tuple) and all(whole(v) for v in value):
        return tuple(int(v) for v in value)
    if kind.base not in (bool, int, float, tuple) and isinstance(value, kind.base):
        return value
    wanted = {bool: "true or false", int: "a whole number", float: "a number",
              tuple: "a tuple of whole numbers", str: "a string"}.get(kind.base, kind.base.__name__)
    raise ConfigError(f"{name} must be {wanted}{' or None' if kind.optional else ''}, got {value!r}")


@dataclass(frozen=True)
class _SettingType:
    base: type
    optional: bool
    choices: tuple[str, ...] = ()


@functools.cache
def _setting_type(key: str) -> _SettingType:
    """The type a setting's text is read as (str for the Literal choices, which it lists), and whether None is
    allowed."""
    hint = typing.get_type_hints(Config)[key]
    arguments = get_args(hint)
    optional = type(None) in arguments
    if optional:
        hint = next(argument for argument in arguments if argument is not type(None))
    base = typing.get_origin(hint) or hint
    choices = get_args(hint) if base is Literal else ()
    return _SettingType(base if isinstance(base, type) else str, optional, choices)


@functools.cache
def _field_docs(name: str) -> dict[str, str]:
    tree = ast.parse(inspect.getsource(globals()[name]))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for statement, following in itertools.pairwise(body):
        if (isinstance(statement, ast.AnnAssign) and isinstance(statement.target, ast.Name)
                and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)):
            docs[statement.target.id] = " ".join(str(following.value.value).split())
    return docs


PRESETS: dict[str, dict[str, Any]] = {
    # The defaults, the usual modern DDPG settings for small control tasks
    # (those of the DDPG baseline in Fujimoto et al., 2018, with a larger batch):
    # - lr 1e-3 for both networks, tau 5e-3, no weight decay: Lillicrap et al.'s
    #   tau 1e-3 and actor lr 1e-4 learn several times slower on Pendulum;
    # - batch 256: steadier critic targets for the same number of steps;
    # - 1000 random steps before learning, to fill the buffer with diverse transitions;
    # - Gaussian noise 0.1, memoryless, which learns as well as Ornstein-Uhlenbeck on these tasks;
    # - alpha 0.6, beta 0.4 -> 1, eps 1e-6: Schaul et al.'s proportional variant.
    # docs/guide/training.md gives what these reach on Pendulum-v1.
    "default": {},
    # The thesis, chapter 5.2 and Table 5.x: Adam with lr 1e-4 (actor) and 1e-3
    # (critic), critic L2 1e-2, gamma 0.99, tau 1e-4, minibatch 64, buffer 10000,
    # 500 episodes of 200 steps, 400-300 networks. It is silent on the rest:
    # - exploration: Ornstein-Uhlenbeck, theta 0.15, sigma 0.2 (Lillicrap et al.);
    # - no random warm-up, learning from the first full minibatch (Algorithm 1
    #   and Lillicrap et al. act with the policy from step one);
    # - alpha 0.6, beta 0.4 annealed to 1, eps 1e-6 (Schaul et al., proportional).
    "thesis": {
        "episodes": 500,
        "max_episode_steps": 200,
        "actor_lr": 1e-4,
        "critic_lr": 1e-3,
        "critic_weight_decay": 1e-2,
        "gamma": 0.99,
        "tau": 1e-4,
        "batch_size": 64,
        "buffer_size": 10_000,
        "random_steps": 0,
        "learning_starts": 64,
        "noise": "ou",
        "noise_sigma": 0.2,
        "noise_theta": 0.15,
    },
    # MuJoCo's locomotion and balance tasks (Hopper, HalfCheetah, InvertedDoublePendulum
    # v5): the settings of TD3's authors (Fujimoto et al., 2018, and their reference code),
    # which the LAP paper keeps:
    # - lr 3e-4 for both networks and 256-256 hidden units, for tasks whose observations
    #   have 11 to 17 dimensions;
    # - the critic takes the action with the observation, at its input, as theirs does
    #   (critic_action_layer 1; DDPG's presets keep Lillicrap et al.'s second layer);
    # - 10,000 uniformly random steps before learning starts (their paper's value; their
    #   later code uses 25,000, a quarter of a 100k-step budget);
    # - batch 256, tau 5e-3, Gaussian exploration noise 0.1: as the defaults;
    # - the environment's own 1000-step limit.
    "mujoco": {
        "actor_lr": 3e-4,
        "critic_lr": 3e-4,
        "hidden_sizes": (256, 256),
        "critic_action_layer": 1,
        "random_steps": 10_000,
        "learning_starts": 10_000,
    },
}


def preset(name: str, **overrides: Any) -> Config:
    """The named preset (``default``, ``thesis`` or ``mujoco``) with some settings changed."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return Config().replace(**{**PRESETS[name], **overrides})
