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
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, get_args

__all__ = ["PRESETS", "Config", "ConfigError", "preset"]

Algorithm = Literal["ddpg", "pe-ddpg", "td3", "pe-td3"]
Prioritization = Literal["proportional", "rank", "lap", "pal"]
CriticLoss = Literal["mse", "huber", "pal"]
NoiseKind = Literal["ou", "gaussian"]
WeightNormalization = Literal["buffer", "batch"]
FinalLayerInit = Literal["lillicrap", "fan_in"]
Device = Literal["cpu", "cuda"]
RealtimeLearner = Literal["async", "sequential"]


# Settings that change what a run writes, not what it computes.
OUTPUT_SETTINGS = ("checkpoint_every", "checkpoint_seconds", "keep_checkpoints", "interrupt_grace", "tensorboard",
                   "eval_every", "eval_episodes")
# Settings that only prioritized replay reads. (beta_start is not one: the beta
# schedule is recorded in episodes.csv, whichever the replay.)
PRIORITIZATION_SETTINGS = ("prioritization", "alpha", "priority_eps", "weight_normalization")
# Settings that only TD3's learner reads.
TD3_SETTINGS = ("policy_delay", "target_noise", "target_noise_clip")
# Settings that only a real-time run (realtime set) reads.
REALTIME_SETTINGS = ("realtime_learner",)
# Settings that only a distributed run (actors set) reads.
DISTRIBUTED_SETTINGS = ("shards", "ray_address", "weight_sync_every", "chunk_size", "samples_per_insert",
                        "ratio_tolerance", "learner_prefetch", "actor_noise_spread", "remote_timeout",
                        "startup_timeout")


class ConfigError(ValueError):
    """A setting that cannot work, with the reason."""


@dataclass(frozen=True)
class Config:
    """Everything a training run depends on; the defaults are the ``default`` preset."""

    algo: Algorithm = "pe-ddpg"
    """``pe-ddpg``: prioritized replay with importance weights (Algorithm 1 of the thesis); ``ddpg``: uniform replay;
    ``td3`` and ``pe-td3``: the same with TD3's learner (twin critics, delayed actor, target smoothing)."""

    prioritization: Prioritization = "proportional"
    """What the PE- algorithms prioritize with. ``proportional`` (Schaul et al., 2016; the thesis): P(i) in
    proportion to (|delta| + eps)^alpha, with importance weights. ``rank`` (Schaul et al.): P(i) in proportion to
    rank(i)^-alpha, rank 1 the largest |delta|, with importance weights (their alpha 0.7, beta 0.5). ``lap``
    (Fujimoto et al., 2020): P(i) in proportion to max(|delta| + eps, 1)^alpha, the Huber critic loss and no
    importance weights (their alpha 0.4). ``pal`` (same authors): uniform sampling with the prioritized
    approximation loss, which has LAP's expected gradient (alpha 0.4). Every variant reads ``alpha`` and
    ``beta_start`` as set (0.6 and 0.4 unless changed); ``pe-ddpg study`` applies the published values quoted here,
    a single run takes them from ``--set alpha=...``."""

    env_id: str = "Pendulum-v1"
    """A gymnasium environment id; it needs Box observations and a bounded Box action space."""

    seed: int = 0
    """Seeds torch, the environment, the exploration noise and the replay buffer: one seed, one run."""

    episodes: int = 100
    """Training episodes (the run's budget unless ``steps`` is set)."""

    steps: int | None = None
    """When set, the run's budget in environment steps instead of episodes: the run ends at this step, cutting the
    episode in progress (recorded as an episode), and beta is annealed over these steps. For tasks whose episodes
    end early (Hopper), where an episode budget would mean unequal amounts of experience."""

    max_episode_steps: int | None = None
    """Steps after which an episode is truncated; None keeps the environment's own limit (200 on Pendulum)."""

    hidden_sizes: tuple[int, int] = (400, 300)
    """Units of the two hidden layers of actor and critic (Lillicrap et al., 2016)."""

    critic_action_layer: int = 2
    """The critic's layer the action enters: 2, beside the first hidden layer's output (Lillicrap et al.'s DDPG, the
    thesis), or 1, with the observation (Fujimoto et al.'s TD3)."""

    final_layer_init: FinalLayerInit = "lillicrap"
    """How the output layers of actor and critic start: ``lillicrap``, uniform in +-3e-3 (Lillicrap et al., 2016),
    so that the first actions and Q-values are near 0; or ``fan_in``, uniform in +-1/sqrt(fan-in) as the hidden
    layers (PyTorch's default for a linear layer, which TD3's reference code and Stable-Baselines3 keep)."""

    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""

    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""

    critic_weight_decay: float = 0.0
    """L2 weight decay of the critic (Adam's weight_decay)."""

    gamma: float = 0.99
    """Discount factor."""

    n_step: int = 1
    """Rewards summed into each stored transition: the target is r_t + ... + gamma^(k-1) r_(t+k-1) +
    gamma^k Q'(s_(t+k)), k = n_step but at the end of an episode, where a termination cuts the sum and the
    bootstrap, and a time limit cuts the sum and bootstraps from the last state with gamma^k for the k steps summed
    (pe_ddpg.nstep). 1 is the one-step target of DDPG, TD3 and the thesis."""

    tau: float = 5e-3
    """Soft target update: target <- tau * online + (1 - tau) * target, after every actor update."""

    policy_delay: int = 2
    """TD3: the actor and the targets are updated after every policy_delay-th critic update (DDPG: every one)."""

    target_noise: float = 0.2
    """TD3: standard deviation of the Gaussian noise added to the target action (actions span [-1, 1])."""

    target_noise_clip: float = 0.5
    """TD3: that noise is clipped to [-target_noise_clip, target_noise_clip]."""

    batch_size: int = 256
    """Minibatch size N."""

    buffer_size: int = 1_000_000
    """Replay buffer capacity Z."""

    replay_period: int = 1
    """K of Algorithm 1: one minibatch update every K environment steps."""

    random_steps: int = 1000
    """Steps at the start of the run that take uniformly random actions instead of the policy's."""

    learning_starts: int = 1000
    """Step at which updates begin (it must leave at least one transition in the buffer)."""

    alpha: float = 0.6
    """Prioritization exponent: P(i) is proportional to (|delta_i| + eps) ** alpha; 0 is uniform (Schaul et al., 2016).
    """

    beta_start: float = 0.4
    """Importance-sampling exponent at the start; annealed linearly to 1 at the last step (Schaul et al., 2016)."""

    priority_eps: float = 1e-6
    """Added to |delta| so that no transition's priority is zero."""

    weight_normalization: WeightNormalization = "buffer"
    """How the importance weights (N P(i))^-beta are scaled to at most 1: ``buffer`` divides by their maximum over
    the whole buffer (Schaul et al.; what the buffer returns), ``batch`` by the minibatch's maximum (the thesis's
    Algorithm 1 can be read either way: its max_i may run over the minibatch). With the buffer's maximum, one
    transition of tiny |delta| makes every other weight small; docs/reproduction.md shows what that does next to
    the critic's weight decay."""

    noise: NoiseKind = "gaussian"
    """Exploration noise added to the policy's action: ``gaussian`` (independent per step) or ``ou`` (Ornstein-
    Uhlenbeck)."""

    noise_sigma: float = 0.1
    """Noise scale, in units of half the action range (actions are rescaled to [-1, 1])."""

    noise_theta: float = 0.15
    """Mean reversion of the Ornstein-Uhlenbeck noise, per step."""

    torch_threads: int = 1
    """Threads torch may use; 1 is fastest for these small networks and keeps runs bit-reproducible."""

    flush_denormals: bool = True
    """Flush subnormal floats to zero in torch's CPU kernels. Adam's moments of weights whose gradient is exactly zero
    (dead ReLU units) decay into the subnormal range within a few hundred steps, and arithmetic on subnormals is
    about 100 times slower on x86: without this, steps get 2-3 times slower after a few thousand."""

    checkpoint_every: int = 10
    """Episodes between checkpoints (a checkpoint is also written when the run ends or is stopped)."""

    checkpoint_seconds: float | None = None
    """Also a checkpoint at the first episode end this many seconds of wall time after the last one, for runs whose
    episodes are long or whose checkpoint_every episodes take hours; None: by checkpoint_every alone."""

    interrupt_grace: float = 20.0
    """Seconds a run interrupted by SIGINT or SIGTERM may take to finish the episode in progress before its
    checkpoint (pe_ddpg.lifecycle); an episode not over by then is cut short and played again on resume. With the
    checkpoint's writing, the default fits in Slurm's 30 s between SIGTERM and SIGKILL (docs/guide/runs.md); 0 cuts
    the episode at once."""

    keep_checkpoints: int = 2
    """Checkpoints kept in the run folder; older ones are deleted."""

    tensorboard: bool = False
    """Also write TensorBoard scalars (needs the ``tensorboard`` package)."""

    eval_every: int | None = None
    """Environment steps between evaluations: ``eval_episodes`` episodes of the deterministic policy, without noise,
    on an instance of the task of its own, seeded apart from the training one (as the TD3 and LAP papers and
    Stable-Baselines3's EvalCallback report), written to evaluations.csv; also once at the end of the run. None:
    no evaluation. Evaluating changes nothing that training computes."""

    eval_episodes: int = 10
    """Episodes per evaluation (with eval_every)."""

    realtime: float | None = None
    """Seconds per control period: the task becomes a plant that advances with wall time (pe_ddpg.realtime),
    stepping every period with the action in force, whether or not the agent has decided; a task that integrates
    with a settable dt (Pendulum-v1) integrates over the period, its episodes lasting the same plant time. Timing
    decides what the learner sees, so a real-time run is not bit-reproducible. None: Algorithm 1's loop, the task
    waiting for the agent."""

    realtime_learner: RealtimeLearner = "async"
    """With realtime: ``async``, a learner thread that updates as fast as it can from the same replay while the
    control loop keeps its period (Yuan & Mahmood, 2022); ``sequential``, Algorithm 1's updates inside the control
    loop, each step waiting for its update (for comparison)."""

    device: Device = "cpu"
    """Where the learner's networks live and train: ``cpu``, or ``cuda`` (a CUDA build of torch and a GPU). Acting
    in the environment always runs on the CPU."""

    actors: int | None = None
    """None: the single-process loop above (Algorithm 1). N: Ape-X on Ray (the ``ray`` extra): N rollout actors, each
    with its own environment and exploration noise, feed prioritized replay shards from which one learner samples
    (docs/distributed.md)."""

    shards: int = 1
    """With actors: the replay shards (Ray actors) that buffer_size is split across."""

    ray_address: str | None = None
    """With actors: the Ray cluster to join (``auto``, ``host:port`` or ``ray://host:port``); None starts a local one
    for the run, on the loopback address, and stops it at the end."""

    weight_sync_every: int = 100
    """With actors: learner updates between copies of the networks to the actors (one object-store put, N gets)."""

    chunk_size: int = 50
    """With actors: environment steps an actor takes per rollout call; their transitions, with their initial
    priorities, go to a shard in one insert (the driver hands them on)."""

    samples_per_insert: float | None = None
    """With actors: transitions the learner samples per transition inserted, as Reverb's SampleToInsertRatio (the
    learner waits whenever it would sample more); None is the single-process loop's ratio, batch_size /
    replay_period."""

    ratio_tolerance: float | None = 1000.0
    """With actors: the actors wait while they are more than this many transitions ahead of what the learner has
    sampled at samples_per_insert, which holds the replay ratio near the single-process loop's (Acme's choice; 1000
    learns Pendulum-v1 as that loop does, bench/results/distributed.md). At least chunk_size. None (--free-actors):
    the actors never wait, as in Ape-X, for a plant whose control loop cannot pause; on a fast simulator they then
    outrun the learner, which does a fraction of the updates per step."""

    learner_prefetch: int = 8
    """With actors: batches a thread of the learner draws ahead, in one call per shard, so that the remote hop
    overlaps the gradient steps; 0 draws each batch when the update needs it. What is left over is Ray's cost per
    call, which 8 batches a call halve against 4 (on 2 cores both measured 0.84-0.98x the single-process loop's
    updates per second, run to run; bench/results/distributed.md). The priorities of a batch reach its shard with
    the next call there, so a draw uses priorities at most about 2 x 8 updates old (Ape-X's are older)."""

    actor_noise_spread: float = 2.0
    """With actors: actor i of N explores with noise_sigma * spread ** (2 i / (N - 1) - 1), from noise_sigma / spread
    to noise_sigma * spread, geometrically (Ape-X gives every actor its own exploration); 1 gives all noise_sigma."""

    remote_timeout: float = 60.0
    """With actors: seconds a call to a Ray actor may take before it counts as failed (no call waits longer)."""

    startup_timeout: float = 300.0
    """With actors: seconds the run's shards and actors may take to start (placed on a node, their process started,
    their constructor run) before the run gives up, saying which were not placed and which were still starting.
    On a busy cluster whose workers run at Ray's nice 15, starting can take minutes (docs/distributed.md)."""

    def __post_init__(self) -> None:
        for setting in dataclasses.fields(self):
            # Python's own types from here on (numpy's scalars do not go into config.json).
            object.__setattr__(self, setting.name, _checked_value(setting.name, getattr(self, setting.name)))
        _check_choice("algo", self.algo, Algorithm)
        _check_choice("prioritization", self.prioritization, Prioritization)
        _check_choice("noise", self.noise, NoiseKind)
        _check_choice("weight_normalization", self.weight_normalization, WeightNormalization)
        _check_choice("final_layer_init", self.final_layer_init, FinalLayerInit)
        _check_choice("device", self.device, Device)
        _check_choice("realtime_learner", self.realtime_learner, RealtimeLearner)
        for name in ("episodes", "batch_size", "buffer_size", "replay_period", "torch_threads",
                     "checkpoint_every", "keep_checkpoints", "policy_delay", "n_step", "eval_episodes"):
            _check_positive(name, getattr(self, name))
        for name in ("max_episode_steps", "steps", "eval_every", "checkpoint_seconds"):
            if getattr(self, name) is not None:
                _check_positive(name, getattr(self, name))
        if not (math.isfinite(self.interrupt_grace) and self.interrupt_grace >= 0.0):
            raise ConfigError(f"interrupt_grace must be a finite number of seconds >= 0, got {self.interrupt_grace!r}")
        if len(self.hidden_sizes) != 2:
            raise ConfigError(f"hidden_sizes needs two layer sizes, got {self.hidden_sizes!r}")
        for size in self.hidden_sizes:
            _check_positive("hidden_sizes", size)
        if self.critic_action_layer not in (1, 2):
            raise ConfigError(f"critic_action_layer must be 1 or 2, got {self.critic_action_layer!r}")
        for name in ("actor_lr", "critic_lr"):
            _check_positive(name, getattr(self, name))
        for name, low, high in (("gamma", 0.0, 1.0), ("tau", 0.0, 1.0), ("beta_start", 0.0, 1.0)):
            value = getattr(self, name)
            if not low <= value <= high:
                raise ConfigError(f"{name} must be in [{low}, {high}], got {value!r}")
        if self.tau == 0.0:
            raise ConfigError("tau must be positive: with tau = 0 the targets never learn")
        for name in ("critic_weight_decay", "alpha", "priority_eps", "noise_sigma", "noise_theta", "target_noise",
                     "target_noise_clip"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.random_steps < 0 or self.learning_starts < 0:
            raise ConfigError("random_steps and learning_starts must be >= 0")
        if self.n_step > 1 and self.learning_starts < self.n_step:
            raise ConfigError(f"learning_starts ({self.learning_starts}) must be at least n_step ({self.n_step}): "
                              "the first transition is stored after n_step steps")
        if self.batch_size > self.buffer_size:
            raise ConfigError(f"batch_size ({self.batch_size}) is larger than buffer_size ({self.buffer_size})")
        if not 0 <= self.seed < 2**63:  # torch.manual_seed takes a 64-bit signed integer
            raise ConfigError(f"seed must be in [0, 2**63), got {self.seed}")
        self._check_realtime()
        self._check_distributed()

    def _check_realtime(self) -> None:
        if self.realtime is None:
            if self.realtime_learner != Config.realtime_learner:
                raise ConfigError("realtime_learner: only for a real-time run; set realtime (--realtime PERIOD) too")
            return
        if not (math.isfinite(self.realtime) and self.realtime > 0.0):
            raise ConfigError(f"realtime must be a finite number of seconds above 0, got {self.realtime!r}")
        if self.actors is not None:
            raise ConfigError("realtime does not apply with actors: a real-time run drives one plant, with its "
                              "learner beside it in this process; drop --actors or --realtime")

    def _check_distributed(self) -> None:
        for name in ("shards", "weight_sync_every", "chunk_size", "remote_timeout", "startup_timeout"):
            _check_positive(name, getattr(self, name))
        if self.learner_prefetch < 0:
            raise ConfigError(f"learner_prefetch must be >= 0, got {self.learner_prefetch}")
        if not (math.isfinite(self.actor_noise_spread) and self.actor_noise_spread >= 1.0):
            raise ConfigError(f"actor_noise_spread must be a finite number >= 1, got {self.actor_noise_spread!r}")
        if self.samples_per_insert is not None:
            _check_positive("samples_per_insert", self.samples_per_insert)
        if self.actors is None:
            changed = [name for name in ("shards", "ray_address", "ratio_tolerance")
                       if getattr(self, name) != getattr(Config, name)]
            if changed:
                raise ConfigError(f"{', '.join(changed)}: only for a distributed run; set actors too")
            return
        _check_positive("actors", self.actors)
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
        ignored = set(OUTPUT_SETTINGS)
        if not self.algo.startswith("pe-"):
            ignored |= set(PRIORITIZATION_SETTINGS)
        if not self.twin_delayed:
            ignored |= set(TD3_SETTINGS)
        if self.actors is None:
            ignored |= set(DISTRIBUTED_SETTINGS)
        if self.realtime is None:
            ignored |= set(REALTIME_SETTINGS)
        mine, theirs = self.to_dict(), other.to_dict()
        return [key for key in mine if key not in ignored and mine[key] != theirs[key]]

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
        # strict_ratio (until 2026-12-15, None by default: free actors) is ratio_tolerance, whose default is a
        # tolerance; a single-process run never read it, so there it takes the new default.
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
        return _field_docs(cls.__qualname__)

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


def _check_choice(name: str, value: str, choices: Any) -> None:
    allowed = get_args(choices)
    if value not in allowed:
        raise ConfigError(f"{name} must be one of {', '.join(allowed)}; got {value!r}")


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


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be positive, got {value!r}")


@dataclass(frozen=True)
class _SettingType:
    base: type
    optional: bool


@functools.cache
def _setting_type(key: str) -> _SettingType:
    """The type a setting's text is read as (str for the Literal choices), and whether None is allowed."""
    hint = typing.get_type_hints(Config)[key]
    arguments = get_args(hint)
    optional = type(None) in arguments
    if optional:
        hint = next(argument for argument in arguments if argument is not type(None))
    base = typing.get_origin(hint) or hint
    return _SettingType(base if isinstance(base, type) else str, optional)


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
    # - Gaussian noise 0.1, memoryless, which is as good as Ornstein-Uhlenbeck here;
    # - alpha 0.6, beta 0.4 -> 1, eps 1e-6: Schaul et al.'s proportional variant.
    # docs/presets.md shows what these reach on Pendulum-v1, measured.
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
