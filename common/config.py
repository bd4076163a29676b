"""Run configuration: the paper's co-design hyperparameters per case, TOML overrides, validation.

Resolution order: case preset -> TOML file -> command-line overrides. Every field is
type-checked; an unknown or ill-typed field raises `ConfigError` naming it and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from coaegis.common.ppo_config import PPOConfig

OUTER_WEIGHTS = ("standardised", "raw")  # the mixture update's episode weights (common.mixture)

MODES = ("gmm", "uniform", "fixed")
FINAL_PHASES = ("sample", "fix", "choose")


class ConfigError(ValueError):
    """A configuration field is unknown, ill-typed or out of range."""


@dataclass
class RunConfig:
    """One co-design run. Names follow the paper's Algorithm 1 and hyperparameter table."""

    case: str = "smd"
    """Case study: smd (spring-mass-damper), ppf (pitch-plunge-flap), glider (thermal soaring), a
    plugin's, or gym: any design-conditioned Gymnasium env (case_params.env, case_params.design_space)."""
    mode: str = "gmm"
    """gmm: co-design; uniform: LHS designs over the whole space each outer iteration; fixed: one design."""
    design: str = ""
    """The design for mode=fixed, e.g. "k=0.5,c=-0.2"."""
    seed: int = 0
    """Seeds every random stream of the run (mixture, envs, action noise, minibatches)."""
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
    """alpha_prune: fraction of live components dropped at each prune stage."""
    n_step: int = 256
    """N_step: steps per env slot per PPO batch."""
    episode_steps: int = 0
    """Episode time limit in control steps; 0 keeps the case's own (smd 256, ppf 512, glider 1024)."""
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
    the more batches each gets (n_design x n_eval x eval_max_batches gives every prune the first
    prune's cost). 0: off (eval_max_batches alone)."""
    eval_z: float = 2.0
    """Adaptive evaluation: half-width, in standard errors, of the paired interval of two components."""
    eval_margin: float = 0.1
    """Adaptive evaluation: indifference margin, as a fraction of the per-episode standard deviation of
    the evaluation's returns; two components whose paired interval lies within it are tied."""
    prune_min_length: float = 0.0
    """Prune only once the policy keeps designs alive: a scheduled prune goes ahead only if some
    live component's evaluation episodes last on average at least this fraction of the episode
    limit (episodes the env terminates early, by a crash or a divergence, are short). Otherwise
    the evaluation is recorded as a postponed prune, nothing is dropped, and the prune waits for
    the next N_prune boundary. 0: the paper's schedule, which prunes whatever the policy does."""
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
    design_lr: float = 0.05
    """Adam step size of the mixture update (normalised design coordinates)."""
    design_steps_per_update: int = 1
    """Adam steps per mixture update."""
    outer_weights: str = "standardised"
    """Episode weights of the mixture update's negative log-likelihood: "standardised" returns
    (mean 0, std 1 over the update's episodes) or "raw" returns, the paper's Eq. literally."""
    init_std_fraction: float = 0.1
    """Initial standard deviation of every component, as a fraction of each parameter's span."""
    learner_threads: int = 1
    """Torch threads of the learner's PPO update (the rollout workers wait for it, so on a
    machine with more cores than workers it can have them). The update's floats depend on it
    (torch splits its sums by thread count), not on the machine: a run and its resume use the
    value in its config."""
    checkpoint_every: int = 10
    """Learner and optimiser checkpoint interval, in PPO updates (and always at the end)."""
    round_timeout_s: float = 120.0
    """How long a service waits on a live peer that makes no progress (a round, a query) before failing."""
    peer_wait_s: float = 600.0
    """How long the learner waits for a lost optimiser, or for any worker, to come (back) before failing."""
    case_params: dict = field(default_factory=dict)
    """Overrides of the case's own parameters (SMDParams, PPFParams, GliderParams fields of
    bool, int or float type), e.g. {"terminal_penalty": True} for ppf; {}: the case as built."""
    ppo: PPOConfig = field(default_factory=PPOConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ConfigError(f"{name}: {what} (got {getattr(self, name)!r})")

        from coaegis.common.cases import available_cases  # (cases do not import the config)

        need(self.case in available_cases(), "case", f"must be one of {', '.join(available_cases())}")
        need(self.mode in MODES, "mode", f"must be one of {', '.join(MODES)}")
        need(self.mode != "fixed" or bool(self.design), "design", "mode=fixed needs a design such as k=0.5,c=-0.2")
        for name in ("n_env", "n_design", "n_inner", "n_prune", "n_step", "n_eval", "total_steps",
                     "design_steps_per_update", "checkpoint_every", "eval_max_batches", "learner_threads"):
            need(getattr(self, name) >= 1, name, "must be >= 1")
        need(self.n_freeze >= 0, "n_freeze", "must be >= 0")
        need(self.eval_max_episodes >= 0, "eval_max_episodes", "must be >= 0 (0: off)")
        need(self.final_candidates >= 0, "final_candidates", "must be >= 0 (0: the means alone)")
        need(self.final_episodes >= 0, "final_episodes", "must be >= 0 (0: n_eval)")
        need(self.episode_steps >= 0, "episode_steps", "must be >= 0 (0: the case's own limit)")
        need(self.total_steps % self.n_env == 0, "total_steps", f"must be a multiple of n_env={self.n_env}")
        need(0.0 <= self.prune_fraction < 1.0, "prune_fraction", "must be in [0, 1)")
        need(self.design_lr > 0 and math.isfinite(self.design_lr), "design_lr", "must be a positive number")
        need(0 < self.init_std_fraction <= 1, "init_std_fraction", "must be in (0, 1]")
        need(self.final_phase in FINAL_PHASES, "final_phase", f"must be one of {', '.join(FINAL_PHASES)}")
        need(self.final_phase != "choose" or self.final_candidates >= 1, "final_candidates",
             "must be >= 1 with final_phase=choose (it chooses among the survivor's mean and these draws)")
        need(not (self.final_pruned and self.final_phase == "choose"), "final_pruned",
             "cannot be true with final_phase=choose (the design chosen after the last prune is the run's); "
             "set final_pruned=false with it (the glider preset sets it true)")
        need(self.outer_weights in OUTER_WEIGHTS, "outer_weights", f"must be one of {', '.join(OUTER_WEIGHTS)}")
        need(self.eval_z > 0 and math.isfinite(self.eval_z), "eval_z", "must be a positive number")
        need(self.eval_margin >= 0 and math.isfinite(self.eval_margin), "eval_margin", "must be >= 0")
        need(0.0 <= self.prune_min_length <= 1.0, "prune_min_length", "must be in [0, 1]")
        need(self.prune_min_return is None or math.isfinite(self.prune_min_return), "prune_min_return",
             "must be a finite number (or left out: off)")
        need(self.round_timeout_s > 0, "round_timeout_s", "must be positive")
        need(self.peer_wait_s > 0, "peer_wait_s", "must be positive")
        if not isinstance(self.case_params, dict):
            raise ConfigError(f"case_params: expected a table, got {self.case_params!r}")
        if self.case_params:
            from coaegis.common.cases import describe_case, settable_params  # (cases do not import the config)

            try:
                params = describe_case(self.case, self.case_params, self.episode_steps).params
            except ValueError as exc:
                raise ConfigError(f"case_params: {exc}") from None
            _apply(settable_params(params), "case_params.", self.case_params)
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
        return self.n_step * self.n_env

    @property
    def num_rounds(self) -> int:
        """PPO updates in the run; the last round is shortened to land exactly on total_steps."""
        return -(-self.total_steps // self.steps_per_round)

    @property
    def freeze_steps(self) -> int:
        """The outer loop starts once the step count exceeds N_freeze * N_step * N_env."""
        return self.n_freeze * self.steps_per_round

    def round_steps(self, round_index: int) -> int:
        """Steps per slot in round `round_index`."""
        done = round_index * self.steps_per_round
        return min(self.n_step, (self.total_steps - done) // self.n_env)

    def epoch_end_version(self, valid_from_version: int) -> int:
        """The first policy version after the allocation epoch that starts at `valid_from_version`.

        An epoch lasts until the next multiple of N_inner (mode=fixed keeps one allocation for
        the whole run), and never past the run's last round."""
        if self.mode == "fixed":
            return self.num_rounds
        return min((valid_from_version // self.n_inner + 1) * self.n_inner, self.num_rounds)

    def epoch_steps_left(self, valid_from_version: int, version: int) -> int:
        """Steps per slot from the start of round `version` to the end of its allocation epoch."""
        return sum(self.round_steps(v) for v in range(version, self.epoch_end_version(valid_from_version)))

    def check_episode_limit(self, episode_steps: int) -> None:
        """Co-design learns from the episodes that finish inside an allocation epoch, and an
        episode is only reported if it starts with its whole limit left (see the rollout
        worker), so in mode=gmm one episode must fit in an epoch. Raises ConfigError."""
        epoch = self.n_inner * self.n_step
        if self.mode == "gmm" and epoch < episode_steps:
            raise ConfigError(
                f"n_step: an allocation epoch of n_inner x n_step = {self.n_inner} x {self.n_step} = {epoch} steps "
                f"is shorter than the episode limit of {episode_steps} steps, so no episode would reach the "
                f"design optimiser; raise n_step or n_inner, or set episode_steps <= {epoch}")

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("ppo", "case_params")}
        d["case_params"] = dict(self.case_params)
        d["ppo"] = self.ppo.to_dict()
        return d


# RunConfig fields that only the outer loop of modes gmm and uniform reads. A fixed-mode run
# trains bit for bit the same whatever they are (tested), so a fixed run (a sweep's point) made
# at one preset stands for one made at another that differs only in these.
OUTER_LOOP_FIELDS = ("n_design", "n_freeze", "n_prune", "prune_fraction", "prune_min_length", "prune_min_return",
                     "eval_max_batches", "eval_max_episodes", "eval_z", "eval_margin", "final_candidates",
                     "final_pruned", "final_episodes", "final_phase", "design_lr", "design_steps_per_update",
                     "outer_weights", "init_std_fraction")

# RunConfig fields that only mode gmm reads: a uniform run trains and makes its final choice the
# same whatever they are (tested), so a preset change in them leaves its runs usable.
GMM_ONLY_FIELDS = ("final_pruned",)


def _type_name(tp: Any) -> str:
    return tp if isinstance(tp, str) else getattr(tp, "__name__", str(tp))


def _coerce(section: str, name: str, annotation: str, value: Any) -> Any:
    """Check a TOML/CLI value against a dataclass field annotation (as a string)."""
    label = f"{section}{name}"
    ann = annotation.replace(" ", "")
    if ann == "bool":
        if isinstance(value, bool):
            return value
    elif ann == "int":
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif ann in ("float", "float|None"):
        if value is None and ann == "float|None":
            return None
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif ann == "str":
        if isinstance(value, str):
            return value
    elif ann == "tuple[float,float]":
        if isinstance(value, (list, tuple)) and len(value) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            return tuple(float(v) for v in value)
    elif ann.startswith("tuple[int"):
        if isinstance(value, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            return tuple(value)
    else:
        raise ConfigError(f"{label}: unsupported field type {annotation}")
    raise ConfigError(f"{label}: expected {ann}, got {type(value).__name__} {value!r}")


def _apply(target_fields: dict[str, str], section: str, values: dict) -> dict:
    out = {}
    for key, value in values.items():
        if key not in target_fields:
            allowed = ", ".join(sorted(target_fields))
            raise ConfigError(f"{section}{key}: unknown field (allowed: {allowed})")
        out[key] = _coerce(section, key, target_fields[key], value)
    return out


def build_config(case: str = "smd", file: str | Path | None = None, overrides: dict | None = None) -> RunConfig:
    """Preset for `case`, then the TOML file, then `overrides` (flat; 'ppo.x' keys for PPO fields,
    'case_params.x' for the case's own parameters)."""
    run_fields = {f.name: _type_name(f.type) for f in fields(RunConfig) if f.name not in ("ppo", "case_params")}
    ppo_fields = {f.name: _type_name(f.type) for f in fields(PPOConfig)}
    top: dict[str, Any] = {}
    ppo: dict[str, Any] = {}
    case_params: dict[str, Any] = {}
    if file is not None:
        try:
            data = tomllib.loads(Path(file).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"config file {file}: {exc}") from None
        ppo_table = data.pop("ppo", {})
        if not isinstance(ppo_table, dict):
            raise ConfigError("ppo: expected a table")
        params_table = data.pop("case_params", {})
        if not isinstance(params_table, dict):
            raise ConfigError("case_params: expected a table")
        top.update(_apply(run_fields, "", data))
        ppo.update(_apply(ppo_fields, "ppo.", ppo_table))
        case_params.update(params_table)
    for key, value in (overrides or {}).items():
        if key.startswith("ppo."):
            ppo.update(_apply(ppo_fields, "ppo.", {key[4:]: value}))
        elif key.startswith("case_params."):
            case_params[key[len("case_params."):]] = value  # checked against the case below
        else:
            top.update(_apply(run_fields, "", {key: value}))
    case = top.get("case", case)
    from coaegis.common.cases import describe_case

    try:  # its preset: the paper's table and the case's own choices
        spec = describe_case(case, case_params, top.get("episode_steps", 0))
    except ValueError as exc:  # (the Gymnasium adapter's refusals name their option themselves)
        raise ConfigError(str(exc) if str(exc).startswith(("--", "case ")) else f"case: {exc}") from None
    merged = {**spec.preset, "case": case, **top}
    try:
        ppo_config = PPOConfig(**{**spec.ppo_preset, **ppo})
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return RunConfig(**merged, case_params=case_params, ppo=ppo_config)


def config_from_dict(d: dict) -> RunConfig:
    """Inverse of RunConfig.to_dict (used for resolved configs in run directories)."""
    d = dict(d)
    ppo = d.pop("ppo", {})
    case_params = d.pop("case_params", {})
    if not isinstance(case_params, dict):
        raise ConfigError("case_params: expected a table")
    overrides = {**d, **{f"ppo.{k}": v for k, v in ppo.items() if v is not None},
                 **{f"case_params.{k}": v for k, v in case_params.items()}}
    return build_config(d.get("case", "smd"), overrides=overrides)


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
    d = config.to_dict()
    ppo = d.pop("ppo")
    case_params = d.pop("case_params")
    lines = [f"{k} = {toml_value(v)}" for k, v in d.items() if v is not None]  # None: the default, left out
    lines += ["", "[case_params]"] + [f"{k} = {toml_value(v)}" for k, v in case_params.items()]
    lines += ["", "[ppo]"] + [f"{k} = {toml_value(v)}" for k, v in ppo.items() if v is not None]
    return "\n".join(lines) + "\n"


def replace(config: RunConfig, **changes: Any) -> RunConfig:
    return dataclasses.replace(config, **changes)
