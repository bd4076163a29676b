"""Run configuration: the paper's co-design hyperparameters per case, TOML overrides, validation.

A run is its identity (case, mode, design, seed, episode limit, the case's own parameters) and
four groups of settings, each a documented dataclass: `algorithm` (Algorithm 1's schedule and
the mixture update), `evaluation` (the prune evaluation and the final choice), `transport` (how
the services wait and persist) and `ppo`. A field's full name is dotted: evaluation.n_eval.

Resolution order: case preset -> TOML file -> command-line overrides. Every value is checked
against its dataclass's type hints; an unknown or ill-typed field raises `ConfigError` naming it
by its dotted name and what is allowed. A file or an override may also name a group's field by
its flat name (n_eval = 16, --set n_eval=16), the spelling of the single-table files in run
directories: FLAT_NAMES maps every flat name to its group. docs/config.md has the whole shape.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from coaegis.common.ppo_config import PPOConfig

OUTER_WEIGHTS = ("standardised", "raw")  # the mixture update's episode weights (common.mixture)

MODES = ("gmm", "uniform", "fixed")
FINAL_PHASES = ("sample", "fix", "choose")


class ConfigError(ValueError):
    """A configuration field is unknown, ill-typed or out of range."""


def _field_value(obj: Any, name: str) -> Any:
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def _checker(obj: Any, prefix: str = "") -> Callable[[bool, str, str], None]:
    """need(ok, name, what): raise ConfigError "PREFIX.NAME: WHAT (got VALUE)" unless ok; `name`
    may be dotted (evaluation.n_eval) to reach into a group of `obj`."""

    def need(ok: bool, name: str, what: str) -> None:
        if not ok:
            raise ConfigError(f"{prefix}{name}: {what} (got {_field_value(obj, name)!r})")

    return need


@dataclass
class AlgorithmConfig:
    """The schedule of the paper's Algorithm 1 (its symbols N_total, N_env, ... as named in its
    hyperparameter table) and the gradient update of the design mixture."""

    total_steps: int = 300_000
    """N_total: environment steps over all slots; must be a multiple of n_env."""
    n_env: int = 16
    """N_env: parallel environment slots, spread over the workers."""
    n_design: int = 8
    """N_design: initial mixture components."""
    n_freeze: int = 10
    """N_freeze: PPO updates before the outer loop may update the mixture (warm start)."""
    n_inner: int = 3
    """N_inner: PPO updates per outer iteration (designs are resampled every outer iteration)."""
    n_prune: int = 5
    """N_prune: outer iterations between evaluation-and-prune stages."""
    prune_fraction: float = 0.5
    """alpha_prune: fraction of live components dropped at each prune stage, in [0, 1)."""
    n_step: int = 256
    """N_step: steps per env slot per PPO batch (control steps)."""
    design_lr: float = 0.05
    """Adam step size of the mixture update (normalised design coordinates)."""
    design_steps_per_update: int = 1
    """Adam steps per mixture update."""
    outer_weights: str = "standardised"
    """Episode weights of the mixture update's negative log-likelihood: "standardised" returns
    (mean 0, std 1 over the update's episodes) or "raw" returns, the paper's Eq. literally."""
    init_std_fraction: float = 0.1
    """Initial standard deviation of every component, as a fraction of each parameter's span, in (0, 1]."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        need = _checker(self, "algorithm.")
        for name in ("total_steps", "n_env", "n_design", "n_inner", "n_prune", "n_step", "design_steps_per_update"):
            need(getattr(self, name) >= 1, name, "must be >= 1")
        need(self.n_freeze >= 0, "n_freeze", "must be >= 0")
        need(0.0 <= self.prune_fraction < 1.0, "prune_fraction", "must be in [0, 1)")
        need(self.design_lr > 0 and math.isfinite(self.design_lr), "design_lr", "must be a positive number")
        need(self.outer_weights in OUTER_WEIGHTS, "outer_weights", f"must be one of {', '.join(OUTER_WEIGHTS)}")
        need(0 < self.init_std_fraction <= 1, "init_std_fraction", "must be in (0, 1]")


@dataclass
class EvaluationConfig:
    """The evaluation that decides each prune (N_eval episodes per component, or more with the
    adaptive rules), the rules that postpone a prune, and the final choice of the run's design."""

    n_eval: int = 8
    """N_eval: designs sampled per component at each evaluation (the paper leaves it open)."""
    eval_max_batches: int = 1
    """Adaptive prune evaluation: up to this many batches of n_eval episodes per component, added
    until every survivor is separated from every pruned component or equivalent to it (below);
    1: the paper's single batch of N_eval."""
    eval_max_episodes: int = 0
    """Adaptive evaluation: an episode budget per prune that raises the batch cap as components
    are pruned. Another batch is also due while the evaluation, with it, would fly at most this
    many episodes in all (live components x n_eval x batches), so the fewer components are left,
    the more batches each gets (algorithm.n_design x n_eval x eval_max_batches gives every prune
    the first prune's cost). 0: off (eval_max_batches alone)."""
    eval_z: float = 2.0
    """Adaptive evaluation: half-width, in standard errors, of the paired interval of two components."""
    eval_margin: float = 0.1
    """Adaptive evaluation: indifference margin, as a fraction of the per-episode standard deviation of
    the evaluation's returns; two components whose paired interval lies within it are tied."""
    prune_min_length: float = 0.0
    """Prune only once the policy keeps designs alive: a scheduled prune goes ahead only if some
    live component's evaluation episodes last on average at least this fraction of the episode
    limit, in [0, 1] (episodes the env terminates early, by a crash or a divergence, are short).
    Otherwise the evaluation is recorded as a postponed prune, nothing is dropped, and the prune
    waits for the next N_prune boundary. 0: the paper's schedule, which prunes whatever the
    policy does."""
    prune_min_return: float | None = None
    """Prune only once the policy earns something: a scheduled prune goes ahead only if some live
    component's evaluation episodes return on average at least this much (in the case's return
    units); otherwise it is postponed as under prune_min_length, and both rules must pass. A
    long episode can still end in a crash: the return sees what the length does not. None: off
    (the paper's schedule)."""
    final_candidates: int = 0
    """mode=gmm's final choice: besides each live component's mean design, this many designs
    drawn from each live component, each flown by the final policy on final_episodes episodes
    (the episode seeds the means meet); the best of them all is the run's best design. It
    matches the choice to the policy, as mode=uniform's best-of-N_design LHS designs is. With
    final_phase="choose" the choice is made after the last prune instead (final_phase).
    0: the means alone (Algorithm 1)."""
    final_pruned: bool = False
    """mode=gmm's final choice also flies every pruned component's mean, where its prune left it,
    by the final policy on final_episodes episodes (the seeds the other candidates meet), and the
    run's best design may be one of them. A prune is decided on a few episodes under the policy of
    its moment; this judges it again with the policy the design will be flown by. False: the live
    components' means and their final_candidates draws alone."""
    final_episodes: int = 0
    """Episodes per candidate of the final choice: each mean and final_candidates design (gmm),
    each of the N_design LHS designs (uniform), the one design (fixed), and final_phase="choose"'s
    candidates; more episodes, a less noisy choice. 0: n_eval."""
    final_phase: str = "sample"
    """What mode=gmm trains on once the last prune has left one component: "sample" designs from
    it as Algorithm 1 does; "fix" its mean design (the design the run reports) and stop updating
    the mixture, so the policy specialises on the design it will be judged with; or "choose" the
    best of its mean and final_candidates designs drawn from it, each flown by the policy of that
    moment on final_episodes episodes, then fix that one as "fix" does (the run reports it)."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        need = _checker(self, "evaluation.")
        need(self.n_eval >= 1, "n_eval", "must be >= 1")
        need(self.eval_max_batches >= 1, "eval_max_batches", "must be >= 1")
        need(self.eval_max_episodes >= 0, "eval_max_episodes", "must be >= 0 (0: off)")
        need(self.eval_z > 0 and math.isfinite(self.eval_z), "eval_z", "must be a positive number")
        need(self.eval_margin >= 0 and math.isfinite(self.eval_margin), "eval_margin", "must be >= 0")
        need(0.0 <= self.prune_min_length <= 1.0, "prune_min_length", "must be in [0, 1]")
        need(self.prune_min_return is None or math.isfinite(self.prune_min_return), "prune_min_return",
             "must be a finite number (or left out: off)")
        need(self.final_candidates >= 0, "final_candidates", "must be >= 0 (0: the means alone)")
        need(self.final_episodes >= 0, "final_episodes", "must be >= 0 (0: n_eval)")
        need(self.final_phase in FINAL_PHASES, "final_phase", f"must be one of {', '.join(FINAL_PHASES)}")


@dataclass
class TransportConfig:
    """How the services of a run wait for each other and persist their state. None of these
    changes what a run computes except learner_threads: the PPO update's floats depend on its
    thread count, so a run and its resume must use the same value (its config.toml keeps it)."""

    round_timeout_s: float = 120.0
    """Seconds a service waits on a live peer that makes no progress (a round, a query) before failing."""
    peer_wait_s: float = 600.0
    """Seconds the learner waits for a lost optimiser, or for any worker, to come (back) before failing."""
    checkpoint_every: int = 10
    """Learner and optimiser checkpoint interval, in PPO updates (and always at the end)."""
    learner_threads: int = 1
    """Torch threads of the learner's PPO update (the rollout workers wait for it, so on a
    machine with more cores than workers it can have them). The update's floats depend on it
    (torch splits its sums by thread count), not on the machine."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        need = _checker(self, "transport.")
        need(self.round_timeout_s > 0, "round_timeout_s", "must be positive")
        need(self.peer_wait_s > 0, "peer_wait_s", "must be positive")
        need(self.checkpoint_every >= 1, "checkpoint_every", "must be >= 1")
        need(self.learner_threads >= 1, "learner_threads", "must be >= 1")


@dataclass
class RunConfig:
    """One co-design run: its identity, then its groups of settings. Names follow the paper's
    Algorithm 1 and hyperparameter table."""

    case: str = "smd"
    """Case study: smd (spring-mass-damper), ppf (pitch-plunge-flap), glider (thermal soaring), a
    plugin's, or gym: any design-conditioned Gymnasium env (case_params.env, case_params.design_space)."""
    mode: str = "gmm"
    """gmm: co-design; uniform: LHS designs over the whole space each outer iteration; fixed: one design."""
    design: str = ""
    """The design for mode=fixed, e.g. "k=0.5,c=-0.2"."""
    seed: int = 0
    """Seeds every random stream of the run (mixture, envs, action noise, minibatches)."""
    episode_steps: int = 0
    """Episode time limit in control steps; 0 keeps the case's own (smd 256, ppf 512, glider 1024)."""
    case_params: dict = field(default_factory=dict)
    """Overrides of the case's own parameters (SMDParams, PPFParams, GliderParams fields of
    bool, int or float type), e.g. {"terminal_penalty": True} for ppf; {}: the case as built."""
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    """Algorithm 1's schedule and the mixture update."""
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    """The prune evaluation and the final choice."""
    transport: TransportConfig = field(default_factory=TransportConfig)
    """Timeouts, checkpoints and the learner's threads."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """The PPO update."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        need = _checker(self)
        from coaegis.common.cases import available_cases  # (cases do not import the config)

        need(self.case in available_cases(), "case", f"must be one of {', '.join(available_cases())}")
        need(self.mode in MODES, "mode", f"must be one of {', '.join(MODES)}")
        need(self.mode != "fixed" or bool(self.design), "design", "mode=fixed needs a design such as k=0.5,c=-0.2")
        need(self.episode_steps >= 0, "episode_steps", "must be >= 0 (0: the case's own limit)")
        for name, kind in GROUPS.items():
            group = getattr(self, name)
            if not isinstance(group, kind):
                raise ConfigError(f"{name}: expected {kind.__name__}, got {type(group).__name__}")
            if name != "ppo":
                group.validate()
        algorithm, evaluation = self.algorithm, self.evaluation
        need(algorithm.total_steps % algorithm.n_env == 0, "algorithm.total_steps",
             f"must be a multiple of algorithm.n_env={algorithm.n_env}")
        need(evaluation.final_phase != "choose" or evaluation.final_candidates >= 1, "evaluation.final_candidates",
             "must be >= 1 with evaluation.final_phase=choose (it chooses among the survivor's mean and these draws)")
        need(not (evaluation.final_pruned and evaluation.final_phase == "choose"), "evaluation.final_pruned",
             "cannot be true with evaluation.final_phase=choose (the design chosen after the last prune is the "
             "run's); set evaluation.final_pruned=false with it (the glider preset sets it true)")
        if not isinstance(self.case_params, dict):
            raise ConfigError(f"case_params: expected a table, got {self.case_params!r}")
        if self.case_params:
            from coaegis.common.cases import describe_case, settable_params  # (cases do not import the config)

            try:
                params = describe_case(self.case, self.case_params, self.episode_steps).params
            except ValueError as exc:
                raise ConfigError(f"case_params: {exc}") from None
            settable = settable_params(params)
            for key, value in self.case_params.items():
                if key not in settable:
                    raise ConfigError(f"case_params.{key}: unknown field (allowed: {', '.join(sorted(settable))})")
                _coerce(f"case_params.{key}", settable[key], value)
            self.case_spec()  # a value the case's parameter class refuses

    def case_spec(self):
        """The run's case (common.cases.CaseSpec): its episode limit and case_params applied.
        Raises ConfigError naming the field the case refuses."""
        from coaegis.common.cases import get_case

        try:
            return get_case(self.case, self.episode_steps, self.case_params)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

    # --- derived schedule quantities ----------------------------------------------------
    @property
    def steps_per_round(self) -> int:
        return self.algorithm.n_step * self.algorithm.n_env

    @property
    def num_rounds(self) -> int:
        """PPO updates in the run; the last round is shortened to land exactly on total_steps."""
        return -(-self.algorithm.total_steps // self.steps_per_round)

    @property
    def freeze_steps(self) -> int:
        """The outer loop starts once the step count exceeds N_freeze * N_step * N_env."""
        return self.algorithm.n_freeze * self.steps_per_round

    def round_steps(self, round_index: int) -> int:
        """Steps per slot in round `round_index`."""
        done = round_index * self.steps_per_round
        return min(self.algorithm.n_step, (self.algorithm.total_steps - done) // self.algorithm.n_env)

    def epoch_end_version(self, valid_from_version: int) -> int:
        """The first policy version after the allocation epoch that starts at `valid_from_version`.

        An epoch lasts until the next multiple of N_inner (mode=fixed keeps one allocation for
        the whole run), and never past the run's last round."""
        if self.mode == "fixed":
            return self.num_rounds
        n_inner = self.algorithm.n_inner
        return min((valid_from_version // n_inner + 1) * n_inner, self.num_rounds)

    def epoch_steps_left(self, valid_from_version: int, version: int) -> int:
        """Steps per slot from the start of round `version` to the end of its allocation epoch."""
        return sum(self.round_steps(v) for v in range(version, self.epoch_end_version(valid_from_version)))

    def check_episode_limit(self, episode_steps: int) -> None:
        """Co-design learns from the episodes that finish inside an allocation epoch, and an
        episode is only reported if it starts with its whole limit left (see the rollout
        worker), so in mode=gmm one episode must fit in an epoch. Raises ConfigError."""
        n_inner, n_step = self.algorithm.n_inner, self.algorithm.n_step
        epoch = n_inner * n_step
        if self.mode == "gmm" and epoch < episode_steps:
            raise ConfigError(
                f"algorithm.n_step: an allocation epoch of n_inner x n_step = {n_inner} x {n_step} = {epoch} steps "
                f"is shorter than the episode limit of {episode_steps} steps, so no episode would reach the "
                f"design optimiser; raise algorithm.n_step or algorithm.n_inner, or set episode_steps <= {epoch}")

    def to_dict(self) -> dict:
        """The config as plain data in the nested shape of its TOML file: the identity fields,
        case_params, then one table per group (config_from_dict reads it back)."""
        d: dict[str, Any] = {name: getattr(self, name) for name in IDENTITY}
        d["case_params"] = dict(self.case_params)
        for name in GROUPS:
            group = getattr(self, name)
            d[name] = group.to_dict() if name == "ppo" else {f.name: getattr(group, f.name) for f in fields(group)}
        return d


# The groups of RunConfig, by table name, and its own fields besides them and case_params.
GROUPS: dict[str, type] = {"algorithm": AlgorithmConfig, "evaluation": EvaluationConfig,
                           "transport": TransportConfig, "ppo": PPOConfig}
IDENTITY = ("case", "mode", "design", "seed", "episode_steps")
TABLES = (*GROUPS, "case_params")

# Every group field that a file or an override may also give by its bare name, at the top of a
# TOML file or as --set NAME=VALUE (the shape of the single-table config.toml files in run
# directories), and its dotted name. PPO's fields have always been spelled ppo.NAME.
FLAT_NAMES: dict[str, str] = {
    "total_steps": "algorithm.total_steps",
    "n_env": "algorithm.n_env",
    "n_design": "algorithm.n_design",
    "n_freeze": "algorithm.n_freeze",
    "n_inner": "algorithm.n_inner",
    "n_prune": "algorithm.n_prune",
    "prune_fraction": "algorithm.prune_fraction",
    "n_step": "algorithm.n_step",
    "design_lr": "algorithm.design_lr",
    "design_steps_per_update": "algorithm.design_steps_per_update",
    "outer_weights": "algorithm.outer_weights",
    "init_std_fraction": "algorithm.init_std_fraction",
    "n_eval": "evaluation.n_eval",
    "eval_max_batches": "evaluation.eval_max_batches",
    "eval_max_episodes": "evaluation.eval_max_episodes",
    "eval_z": "evaluation.eval_z",
    "eval_margin": "evaluation.eval_margin",
    "prune_min_length": "evaluation.prune_min_length",
    "prune_min_return": "evaluation.prune_min_return",
    "final_candidates": "evaluation.final_candidates",
    "final_pruned": "evaluation.final_pruned",
    "final_episodes": "evaluation.final_episodes",
    "final_phase": "evaluation.final_phase",
    "round_timeout_s": "transport.round_timeout_s",
    "peer_wait_s": "transport.peer_wait_s",
    "checkpoint_every": "transport.checkpoint_every",
    "learner_threads": "transport.learner_threads",
}

# RunConfig fields that only the outer loop of modes gmm and uniform reads. A fixed-mode run
# trains bit for bit the same whatever they are (tested), so a fixed run (a sweep's point) made
# at one preset stands for one made at another that differs only in these.
OUTER_LOOP_FIELDS = ("algorithm.n_design", "algorithm.n_freeze", "algorithm.n_prune", "algorithm.prune_fraction",
                     "algorithm.design_lr", "algorithm.design_steps_per_update", "algorithm.outer_weights",
                     "algorithm.init_std_fraction", "evaluation.prune_min_length", "evaluation.prune_min_return",
                     "evaluation.eval_max_batches", "evaluation.eval_max_episodes", "evaluation.eval_z",
                     "evaluation.eval_margin", "evaluation.final_candidates", "evaluation.final_pruned",
                     "evaluation.final_episodes", "evaluation.final_phase")

# RunConfig fields that only mode gmm reads: a uniform run trains and makes its final choice the
# same whatever they are (tested), so a preset change in them leaves its runs usable.
GMM_ONLY_FIELDS = ("evaluation.final_pruned",)


def dotted_name(name: str) -> str:
    """The dotted name of a field given by its flat name (n_eval -> evaluation.n_eval); any other
    name as it is."""
    return FLAT_NAMES.get(name, name)


# --- type checking ----------------------------------------------------------------------------

@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _type_name(tp: Any) -> str:
    return tp.__name__ if isinstance(tp, type) and typing.get_origin(tp) is None else str(tp)


class _Refused(Exception):
    """A value that does not fit a type (_converted)."""


def _converted(tp: Any, value: Any) -> Any:
    """`value` as a field of type `tp` holds it, strictly: a bool is neither an int nor a float,
    an int is a float (TOML writes 2 for 2.0), a list is a tuple of the element types. Raises
    _Refused, or ConfigError for a type the config cannot read."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is not type(None):
                try:
                    return _converted(arg, value)
                except _Refused:
                    pass
        raise _Refused
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise _Refused
        kinds = (args[0],) * len(value) if len(args) == 2 and args[1] is Ellipsis else args
        if len(kinds) != len(value):
            raise _Refused
        return tuple(_converted(k, v) for k, v in zip(kinds, value))
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        ok = False
    elif tp is str:
        ok = isinstance(value, str)
    else:
        raise ConfigError(f"unsupported field type {_type_name(tp)}")
    if not ok:
        raise _Refused
    return value


def _coerce(label: str, tp: Any, value: Any) -> Any:
    """`value` (from TOML, --set or a preset) checked against the type `tp` of the field `label`."""
    try:
        return _converted(tp, value)
    except _Refused:
        raise ConfigError(f"{label}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}") from None
    except ConfigError as exc:
        raise ConfigError(f"{label}: {exc}") from None


def _unknown(name: str, allowed: list[str]) -> ConfigError:
    close = difflib.get_close_matches(name, [*allowed, *FLAT_NAMES], n=1)
    hint = f"; did you mean {dotted_name(close[0])}?" if close else ""
    return ConfigError(f"{name}: unknown field (allowed: {', '.join(allowed)}){hint}")


def _checked(name: str, value: Any) -> Any:
    """The value of the field `name` (dotted) checked against its type; case_params are left to
    the case (RunConfig.validate)."""
    table, dot, key = name.partition(".")
    if not dot:
        if name not in IDENTITY:
            raise _unknown(name, [*IDENTITY, *(f"{t}.*" for t in TABLES)])
        return _coerce(name, _field_types(RunConfig)[name], value)
    if table == "case_params":
        return value
    if table not in GROUPS:
        raise _unknown(name, [*IDENTITY, *(f"{t}.*" for t in TABLES)])
    types_ = _field_types(GROUPS[table])
    if key not in types_:
        raise _unknown(name, [f"{table}.{k}" for k in sorted(types_)])
    return _coerce(name, types_[key], value)


def _spellings(values: Mapping) -> Iterator[tuple[str, str, Any]]:
    """(dotted name, the name as written, value) of every field in `values`, whether it is in a
    table ({"evaluation": {"n_eval": 16}}, a TOML [evaluation] table), dotted ("evaluation.n_eval")
    or flat ("n_eval")."""
    for key, value in values.items():
        if key in TABLES:
            if not isinstance(value, Mapping):
                raise ConfigError(f"{key}: expected a table, got {type(value).__name__} {value!r}")
            for sub, v in value.items():
                yield f"{key}.{sub}", f"[{key}] {sub}", v
        else:
            yield dotted_name(key), key, value


def _by_dotted_name(values: Mapping | None, check: bool, later_wins: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {}
    written: dict[str, str] = {}
    for name, as_written, value in _spellings(values or {}):
        if check:
            value = _checked(name, value)
        if name in out and out[name] != value and not later_wins:
            raise ConfigError(f"{name}: given twice, as {written[name]} = {out[name]!r} and "
                              f"{as_written} = {value!r}; keep one")
        out[name] = value
        written.setdefault(name, as_written)
    return out


def canonical(values: Mapping | None) -> dict[str, Any]:
    """`values`, in any spelling (tables, dotted or flat names, mixed), as {dotted name: value},
    each value checked against its field's type. A field given twice, under two spellings with
    different values, is a ConfigError naming both."""
    return _by_dotted_name(values, check=True)


def nested(values: Mapping) -> dict[str, Any]:
    """`values` (a config.toml's table, in any spelling) in the nested shape of RunConfig.to_dict,
    as written: no preset, no type checks, unknown names kept. For readers of a run directory
    that look up a field or two and need not build the run (its case may be a plugin's). A field
    given twice with different values is a ConfigError, as in `canonical`."""
    out: dict[str, Any] = {}
    for name, value in _by_dotted_name(values, check=False).items():
        table, dot, key = name.partition(".")
        if dot:
            out.setdefault(table, {})[key] = value
        else:
            out[name] = value
    return out


# --- building a config ------------------------------------------------------------------------

def _assemble(values: dict[str, Any]) -> RunConfig:
    """The RunConfig of {dotted name: checked value}; what is not there takes the dataclasses' defaults."""
    top = {k: v for k, v in values.items() if k in IDENTITY}
    case_params = {k.partition(".")[2]: v for k, v in values.items() if k.startswith("case_params.")}
    groups = {}
    for table, kind in GROUPS.items():
        prefix = table + "."
        try:
            groups[table] = kind(**{k[len(prefix):]: v for k, v in values.items() if k.startswith(prefix)})
        except ValueError as exc:  # (PPOConfig names its field as ppo.NAME)
            raise ConfigError(str(exc)) from None
    return RunConfig(**top, case_params=case_params, **groups)


def build_config(case: str = "smd", file: str | Path | None = None, overrides: Mapping | None = None) -> RunConfig:
    """Preset for `case`, then the TOML file, then `overrides`: {name: value} with dotted names
    ('evaluation.n_eval', 'ppo.learning_rate', 'case_params.x'), flat ones ('n_eval') or a
    group's table ({'evaluation': {'n_eval': 16}})."""
    given: dict[str, Any] = {}
    if file is not None:
        try:
            data = tomllib.loads(Path(file).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"config file {file}: {exc}") from None
        given.update(canonical(data))
    given.update(canonical(overrides))
    case = given.get("case", case)
    case_params = {k.partition(".")[2]: v for k, v in given.items() if k.startswith("case_params.")}
    from coaegis.common.cases import describe_case

    try:  # its preset: the paper's table and the case's own choices
        spec = describe_case(case, case_params, given.get("episode_steps", 0))
    except ValueError as exc:  # (the Gymnasium adapter's refusals name their option themselves)
        raise ConfigError(str(exc) if str(exc).startswith(("--", "case ")) else f"case: {exc}") from None
    try:  # a plugin builds its preset by spreading a built-in's and setting fields after it, in either spelling
        preset = {**_by_dotted_name(spec.preset, check=True, later_wins=True), **canonical({"ppo": dict(spec.ppo_preset)})}
    except ConfigError as exc:
        raise ConfigError(f"case {case!r}'s preset: {exc}") from None
    return _assemble({**preset, "case": case, **given})


def config_from_dict(d: Mapping) -> RunConfig:
    """Inverse of RunConfig.to_dict (used for resolved configs in run directories); the flat
    spelling of FLAT_NAMES is read too."""
    return build_config(d.get("case", "smd"), overrides=d)


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(config: RunConfig) -> str:
    """The config as a TOML file: the identity at the top, then one table per group (a field that
    is None, its default, is left out)."""
    d = config.to_dict()
    lines = [f"{k} = {toml_value(d[k])}" for k in IDENTITY if d[k] is not None]
    for table in ("algorithm", "evaluation", "transport", "case_params", "ppo"):
        lines += ["", f"[{table}]"] + [f"{k} = {toml_value(v)}" for k, v in d[table].items() if v is not None]
    return "\n".join(lines) + "\n"


def replace(config: RunConfig, **changes: Any) -> RunConfig:
    """A copy of `config` with `changes`, checked as a built config is: an identity field or
    case_params by name, a group's fields as a mapping, or a whole group:

        replace(config, seed=3, evaluation={"n_eval": 16, "final_phase": "fix"}, ppo=PPOConfig())
    """
    out: dict[str, Any] = {}
    for name, value in changes.items():
        if name in FLAT_NAMES:
            table, _, key = FLAT_NAMES[name].partition(".")
            raise ConfigError(f"{name}: a field of {table}: replace(config, {table}={{{key!r}: ...}})")
        if name in GROUPS and isinstance(value, Mapping):
            checked = {key: _checked(f"{name}.{key}", v) for key, v in value.items()}
            try:
                value = dataclasses.replace(getattr(config, name), **checked)
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
        elif name in IDENTITY:
            value = _checked(name, value)
        out[name] = value
    return dataclasses.replace(config, **out)
