"""Simulated case studies: physics as plain functions plus batched simulators, in one registry.

Every case exposes a batched simulator with the same surface (see `BatchedSim`) and is
described by one `CaseSpec`: its design space, sizes, simulator factory, preset
hyperparameters, named designs and optional analysis and report figures. The registry holds a
factory per case name, so the config, the CLI, the report, the workers and the optimiser never
import a case directly (coaegis.common.envs registers the Gymnasium views the registry declares).
The three built-in cases register below, in code (an uninstalled checkout has them too); an
installed package adds its own through the entry-point group `coaegis.cases`, each entry point
naming a factory `(episode_steps: int, params: Mapping | None) -> CaseSpec`.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from coaegis.common.design_space import DesignSpace


class BatchedSim(Protocol):
    """n env slots stepped together, each with its own design and its own random stream."""

    obs_dim: int
    act_dim: int
    episode_steps: int

    def set_designs(self, slots: np.ndarray, designs: np.ndarray) -> None: ...
    def reset(self, slots: np.ndarray) -> np.ndarray: ...
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class CaseSpec:
    name: str
    title: str
    design_space: DesignSpace
    obs_dim: int
    act_dim: int
    episode_steps: int
    make_batch: Callable[[int, Sequence[int]], BatchedSim]
    """make_batch(n_slots, seeds) -> a batched simulator with one seed per slot."""
    params: object = None
    """The case's parameters (SMDParams, PPFParams or GliderParams) its batches are built with."""
    named_designs: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    """Designs a user may give by name (e.g. the glider's "feather" baseline)."""
    preset: Mapping[str, Any] = field(default_factory=dict)
    """RunConfig fields of the case's preset (the paper's table of hyperparameters, and the
    case's own run choices) by dotted name, e.g. {"algorithm.n_env": 8, "evaluation.n_eval": 4}
    (common.config.FLAT_NAMES' flat names are read too); a run's config file and --set override them."""
    ppo_preset: Mapping[str, Any] = field(default_factory=dict)
    """PPOConfig fields the preset changes from PPOConfig's defaults (CleanRL's values)."""
    analysis: str | None = None
    """A plugin case's "module:function(argv)" that `coaegis analyse CASE ARGS...` runs with ARGS
    (the built-in cases' analyses are services: coaegis.services.case_hooks)."""
    report_figures: str | None = None
    """A plugin case's "module:function(report, run)" adding its own figures of one run to
    `coaegis report` (the built-in cases': coaegis.services.case_hooks)."""
    origin: str = "built-in"
    """Where the case comes from: built-in, or the plugin distribution and its version."""

    def identity(self) -> dict:
        """What a worker must share with the learner to join its run: the case, where it comes from
        (a plugin's or an env's distribution and version), its design space and its sizes."""
        env = getattr(self.params, "env", "")
        return {"case": self.name, "origin": self.origin, "env": env if isinstance(env, str) else "",
                "design_space": [[p.name, p.lower, p.upper] for p in self.design_space.parameters],
                "obs_dim": int(self.obs_dim), "act_dim": int(self.act_dim), "episode_steps": int(self.episode_steps)}

    def parse_design(self, text: str) -> np.ndarray:
        """A design from "name=value,..." or from the name of one of named_designs."""
        key = text.strip().lower()
        if key in self.named_designs:
            return self.design_space.from_mapping(self.named_designs[key])
        try:
            return self.design_space.parse(text)
        except ValueError as err:
            if self.named_designs and "=" not in text:
                raise ValueError(f"{err} (or one of the named designs: {', '.join(sorted(self.named_designs))})") \
                    from None
            raise


# The field types a run may override, as the run config checks them.
SETTABLE_TYPES = (bool, int, float, str, tuple[float, float])


def settable_params(params) -> dict[str, Any]:
    """{field: type} of the fields of a case's parameters (a dataclass instance) that a run may
    override: the bool, int, float, str and (low, high) float-pair ones, and those its class
    names in NAMED_VALUES ({field: {name: value}}), which a run sets by name (type str)."""
    named = getattr(type(params), "NAMED_VALUES", {})
    kinds = typing.get_type_hints(type(params))
    names = sorted(f.name for f in dataclasses.fields(params))
    return {k: str if k in named else kinds[k] for k in names if k in named or kinds[k] in SETTABLE_TYPES}


def with_overrides(params, overrides: Mapping | None):
    """A copy of the case parameters `params` (a dataclass) with `overrides` {field: value} of
    settable_params (type-checked by the run config); raises ValueError naming the field for an
    unknown one or an unknown name of a NAMED_VALUES field, or quoting the class for a value it
    refuses."""
    if not overrides:
        return params
    settable = settable_params(params)
    unknown = sorted(set(overrides) - set(settable))
    if unknown:
        raise ValueError(f"case_params.{unknown[0]}: not a settable field of {type(params).__name__} "
                         f"(allowed: {', '.join(settable)})")
    named = getattr(type(params), "NAMED_VALUES", {})
    changes = {}
    for k, v in overrides.items():
        if k in named:
            if v not in named[k]:
                raise ValueError(f"case_params.{k}: unknown {k} {v!r} (known: {', '.join(sorted(named[k]))})")
            changes[k] = named[k][v]
        elif settable[k] is float:
            changes[k] = float(v)
        elif typing.get_origin(settable[k]) is tuple:
            changes[k] = tuple(float(x) for x in v)
        else:
            changes[k] = v
    try:
        return dataclasses.replace(params, **changes)
    except ValueError as exc:
        raise ValueError(f"case_params: {exc}") from None


def algorithm_preset(**values: Any) -> dict[str, Any]:
    """Preset entries of RunConfig's algorithm group: {"algorithm.NAME": value}."""
    return {f"algorithm.{name}": value for name, value in values.items()}


# The paper's table of co-design hyperparameters (appendix), one row per case; fields of a
# preset that are not the paper's are commented where they are set.
_PAPER_TABLE: dict[str, dict[str, Any]] = {
    "smd": algorithm_preset(total_steps=300_000, n_env=16, n_design=8, n_freeze=10, n_inner=3, n_prune=5,
                            prune_fraction=0.5, n_step=256),
    "ppf": algorithm_preset(total_steps=600_000, n_env=16, n_design=8, n_freeze=10, n_inner=3, n_prune=10,
                            prune_fraction=0.5, n_step=256),
    "glider": algorithm_preset(total_steps=6_000_000, n_env=128, n_design=16, n_freeze=10, n_inner=2, n_prune=10,
                               prune_fraction=0.5, n_step=512),
}


def _smd(episode_steps: int, overrides: Mapping | None) -> CaseSpec:
    from coaegis.common.cases import smd

    params = smd.SMDParams(**({"episode_steps": episode_steps} if episode_steps else {}))
    params = with_overrides(params, overrides)
    batch = smd.SpringMassDamperBatch
    return CaseSpec(
        name="smd", title="spring-mass-damper", design_space=smd.SMD_DESIGN_SPACE,
        obs_dim=batch.obs_dim, act_dim=batch.act_dim, episode_steps=params.episode_steps,
        make_batch=lambda n, seeds: batch(n, seeds=list(seeds), params=params), params=params,
        preset=_PAPER_TABLE["smd"],
        # A constant learning rate: annealed to zero, the design co-design keeps at the end gets a
        # third of a fixed run's learning-rate-weighted updates. Measured over five seeds in
        # docs/studies/smd.md; on the pitch-plunge-flap it does not help, so ppf anneals.
        ppo_preset=dict(anneal_lr=False),
    )


def _ppf(episode_steps: int, overrides: Mapping | None) -> CaseSpec:
    from coaegis.common.cases import ppf

    params = ppf.PPFParams(**({"episode_steps": episode_steps} if episode_steps else {}))
    params = with_overrides(params, overrides)
    batch = ppf.PitchPlungeFlapBatch
    return CaseSpec(
        name="ppf", title="pitch-plunge-flap aerofoil", design_space=ppf.PPF_DESIGN_SPACE,
        obs_dim=batch.obs_dim, act_dim=batch.act_dim, episode_steps=params.episode_steps,
        make_batch=lambda n, seeds: batch(n, seeds=list(seeds), params=params), params=params,
        preset=_PAPER_TABLE["ppf"],
    )


def _glider(episode_steps: int, overrides: Mapping | None) -> CaseSpec:
    from coaegis.common.cases import glider

    params = with_overrides(glider.GliderParams(), overrides)
    if episode_steps:  # the mission time limit, in control steps
        params = dataclasses.replace(params, mission_time=episode_steps * params.control_dt)
    batch = glider.ThermalGliderBatch
    return CaseSpec(
        name="glider", title="thermal-soaring flexible glider", design_space=glider.GLIDER_DESIGN_SPACE,
        obs_dim=batch.obs_dim, act_dim=batch.act_dim, episode_steps=params.episode_steps,
        make_batch=lambda n, seeds: batch(n, seeds=list(seeds), params=params), named_designs=glider.NAMED_DESIGNS,
        params=params,
        # Where the preset leaves the paper's table, and why (measured in docs/studies/glider.md):
        # - learner_threads=2: the 65,536-step PPO update takes 1.8 s on one thread, 1.2 s on two,
        #   while the workers wait for it.
        # - n_freeze=20, n_prune=5: the paper's first prune (1.31 M steps) comes before the policy
        #   flies any design (fixed runs leave their return floor at 1.6-1.8 M), so it would judge
        #   noise; this schedule puts the prunes at 1.97-3.93 M.
        # - eval_max_batches=4: adaptive evaluations, so a prune separates what it drops from what
        #   it keeps.
        # - anneal_lr=False: the survivor's last 2.07 M steps get full-size updates.
        # - final_candidates=16, final_episodes=32: two designs' returns on one mission differ by
        #   about 1,700, so 8 missions separate only candidates about 1,200 apart.
        # - final_pruned: a prune is decided under the policy of its moment and never revisited;
        #   the final choice lets the final policy fly the dropped components' means too.
        preset={**_PAPER_TABLE["glider"], "transport.learner_threads": 2, "algorithm.n_freeze": 20,
                "algorithm.n_prune": 5, "evaluation.eval_max_batches": 4, "evaluation.final_candidates": 16,
                "evaluation.final_episodes": 32, "evaluation.final_pruned": True},
        ppo_preset=dict(anneal_lr=False),
    )


def _gym(episode_steps: int, overrides: Mapping | None) -> CaseSpec:
    from coaegis.common.cases import gym_env

    params = with_overrides(gym_env.GymEnvParams(), overrides)
    if not params.env:
        raise NeedsParams(f"case {GYM_CASE!r} co-designs a Gymnasium env: give coaegis run --env PKG.MODULE:ENV_ID "
                          "--design-space NAME=LO:HI[,...] (case_params.env and case_params.design_space)")
    space, obs_dim, act_dim, limit, origin = gym_env.describe_env(params.env, params.design_space, episode_steps)
    return CaseSpec(
        name=GYM_CASE, title=f"Gymnasium env {params.env}", design_space=space, obs_dim=obs_dim, act_dim=act_dim,
        episode_steps=limit, params=params, preset=gym_env.generic_preset(limit), origin=origin,
        make_batch=lambda n, seeds: gym_env.GymEnvBatch(n, list(seeds), params.env, space, limit),
    )


class NeedsParams(ValueError):
    """A case that cannot be built without its case_params (the Gymnasium adapter without an env)."""


GYM_CASE = "gym"  # the case of `coaegis run --env`: any design-conditioned Gymnasium env
CaseFactory = Callable[[int, Mapping | None], CaseSpec]
ENTRY_POINT_GROUP = "coaegis.cases"


@dataclass(frozen=True)
class _Entry:
    factory: CaseFactory | None
    origin: str
    error: str | None = None  # why a plugin's case cannot be built (its import error)
    gym_env: tuple[str, str] | None = None  # (Gymnasium id, "module:Class" of its single-episode view)


_REGISTRY: dict[str, _Entry] = {}
SHADOWED: list[str] = []  # plugins whose case name was taken first
_plugins_loaded = False


def register_case(name: str, factory: CaseFactory, origin: str = "registered in code",
                  gym_env: tuple[str, str] | None = None) -> None:
    """Add a case under `name`, with the Gymnasium id and entry point of its single-episode env if
    it has one (coaegis.common.envs registers those); a name already taken is a ValueError naming
    both origins."""
    if not name or not all(c.isalnum() or c in "_-" for c in name):
        raise ValueError(f"case name {name!r}: use letters, digits, '_' and '-'")
    if name in _REGISTRY and _REGISTRY[name].factory is not factory:
        raise ValueError(f"case {name!r} from {origin}: the name is taken by {_REGISTRY[name].origin}")
    _REGISTRY[name] = _Entry(factory, origin, gym_env=gym_env)


register_case("smd", _smd, "built-in",
              gym_env=("coaegis/SpringMassDamper-v0", "coaegis.common.envs.smd_env:SpringMassDamperEnv"))
register_case("ppf", _ppf, "built-in",
              gym_env=("coaegis/PitchPlungeFlap-v0", "coaegis.common.envs.ppf_env:PitchPlungeFlapEnv"))
register_case("glider", _glider, "built-in",
              gym_env=("coaegis/ThermalGlider-v0", "coaegis.common.envs.glider_env:ThermalGliderEnv"))
register_case(GYM_CASE, _gym, "built-in")


def gym_envs() -> dict[str, tuple[str, str]]:
    """{case: (Gymnasium id, entry point)} of the cases registered in code with a Gymnasium view
    (plugins register their own envs with Gymnasium, if they have any)."""
    return {name: e.gym_env for name, e in sorted(_REGISTRY.items()) if e.gym_env is not None}


def _load_plugins() -> None:
    """The entry points of group coaegis.cases, once; a plugin that fails to import is kept with
    its error, so asking for its case names the plugin and the error."""
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(ep, "dist", None)
        origin = f"plugin {dist.name} {dist.version}" if dist is not None else f"plugin {ep.value}"
        if ep.name in _REGISTRY:  # the first keeps the name; the other is reported, not used
            SHADOWED.append(f"{origin} ({ep.value}) also names a case {ep.name!r}, which is "
                            f"{_REGISTRY[ep.name].origin}'s: ignored")
            continue
        try:
            factory = ep.load()
        except Exception as exc:  # noqa: BLE001 - any import failure of a plugin is reported, not raised here
            _REGISTRY[ep.name] = _Entry(None, origin, f"{origin} ({ep.value}) failed to import: "
                                                      f"{type(exc).__name__}: {exc}")
            continue
        if not callable(factory):
            _REGISTRY[ep.name] = _Entry(None, origin, f"{origin} ({ep.value}) is not a case factory")
            continue
        _REGISTRY[ep.name] = _Entry(factory, origin)


def available_cases() -> list[str]:
    """Every case name: the built-ins, those registered in code and the installed plugins'."""
    _load_plugins()
    return sorted(_REGISTRY)


def case_origins() -> dict[str, tuple[str, str | None]]:
    """{case: (origin, error or None)}, for `coaegis cases`."""
    _load_plugins()
    return {name: (e.origin, e.error) for name, e in sorted(_REGISTRY.items())}


def get_case(name: str, episode_steps: int = 0, params: Mapping | None = None) -> CaseSpec:
    """The case `name`; episode_steps > 0 replaces its episode time limit (control steps) and
    `params` overrides fields of its parameters (see with_overrides)."""
    _load_plugins()
    if name not in _REGISTRY:
        raise ValueError(f"unknown case {name!r} (available: {', '.join(available_cases())})")
    entry = _REGISTRY[name]
    if entry.factory is None:
        raise ValueError(f"case {name!r}: {entry.error}")
    if int(episode_steps) != episode_steps or episode_steps < 0:
        raise ValueError(f"episode_steps must be a non-negative int, got {episode_steps!r}")
    spec = entry.factory(int(episode_steps), params)
    if not isinstance(spec, CaseSpec) or spec.name != name:
        raise ValueError(f"case {name!r} from {entry.origin}: its factory returned "
                         f"{type(spec).__name__} {getattr(spec, 'name', '')!r}, not a CaseSpec named {name!r}")
    if entry.origin == "built-in" and spec.origin != "built-in":  # the adapter names the env's own origin
        return spec
    return spec if spec.origin == entry.origin else dataclasses.replace(spec, origin=entry.origin)


def describe_case(name: str, params: Mapping | None = None, episode_steps: int = 0) -> CaseSpec:
    """The case `name` as built without parameters (its preset, its parameter fields), or, for a
    case that needs them (NeedsParams: the Gymnasium adapter), with `params` and `episode_steps`."""
    try:
        return get_case(name)
    except NeedsParams:
        if not params:
            raise
        return get_case(name, episode_steps, params)


_IDENTITY_WORDS = {"case": "case", "origin": "origin", "env": "Gymnasium env", "design_space": "design space",
                   "obs_dim": "observation size", "act_dim": "action size", "episode_steps": "episode limit"}


def identity_differences(learner: Mapping, worker: Mapping) -> list[str]:
    """How a worker's case (CaseSpec.identity) differs from the learner's, one phrase per field,
    e.g. "origin: the learner's is plugin pend 0.2.0, this worker's plugin pend 0.1.0"; [] if none."""
    out = []
    for key, word in _IDENTITY_WORDS.items():
        if learner.get(key) != worker.get(key):
            out.append(f"{word}: the learner's is {_shown(learner.get(key))}, this worker's {_shown(worker.get(key))}")
    return out


def _shown(value) -> str:
    if isinstance(value, list) and all(isinstance(p, list) and len(p) == 3 for p in value):
        return ", ".join(f"{n}=[{lo:g}, {hi:g}]" for n, lo, hi in value) or "empty"
    return repr(value)


def load_hook(path: str) -> Callable:
    """The function a CaseSpec's "module:function" field (analysis, report_figures) names,
    imported only when it is used (a case's analysis may need more than its simulator)."""
    import importlib

    module, sep, name = path.partition(":")
    if not sep or not module or not name:
        raise ValueError(f"{path!r}: expected 'module:function'")
    return getattr(importlib.import_module(module), name)


# The seed streams of `slot_seed`, one per use, so no two uses ever draw the same seed:
ENV_STREAM = 0  # a slot's environment (rollout workers)
NOISE_STREAM = 1  # a slot's action noise (rollout workers)
EVAL_STREAM = 2  # the design optimiser's evaluation episodes
REEVALUATION_STREAM = 3  # `coaegis evaluate`'s fresh episodes
SELECTION_STREAM = 4  # `coaegis evaluate --choose`'s selection episodes (never the fresh ones)


def slot_seed(run_seed: int, slot: int, stream: int, generation: int = 0) -> int:
    """A 63-bit seed for one slot's stream (one of the *_STREAM constants above) that depends on
    nothing but the run seed and the slot, so a slot behaves the same whichever worker steps it."""
    return int(np.random.SeedSequence([run_seed, slot, stream, generation]).generate_state(1, np.uint64)[0] >> 1)
