"""Shared fixtures, and the split of the suite into two tiers.

`pytest -m "not integration"` (`make test-fast`) is the unit tier: in-process tests of the pure
cores, the physics against closed forms, config, messages, the mixture and the PPO maths, in
well under two minutes on two cores, so it can be run after every edit. The `integration` tests
start real processes, sockets, Zenoh sessions or routers, network namespaces, a browser or a
container tool, or train for more than a few seconds. `make test` and CI run both tiers: the
unit tier is a quick first look, never the verdict.

Nobody has to remember the marker: collection classifies every test, and a test is integration
when

1. its code, or that of a fixture it uses (directly or through other fixtures), reaches a
   process or transport entry point: a name it loads or imports resolves to one of the modules
   in `TRANSPORT_MODULES` (subprocess, socket, zenoh, selenium, ...) or to one of the objects
   in `TRANSPORT_OBJECTS` (coaegis's Bus, launcher, supervisor and study runner, aiohttp's
   server and client). The scan reads the names in each function's bytecode and follows them
   into whatever is defined under tests/ (runs.py, _cluster.py, _netns.py, _browser.py, other
   test modules, their classes), but not into coaegis or third-party code: that is why the
   coaegis entry points are listed by name. A new test that runs `coaegis(...)`, takes
   `short_run` or builds a `Bus` is integration without anyone deciding it;
2. its node id is in `SLOW`: in-process tests that are slow by measurement, mostly training;
3. it, or its module (`pytestmark`), says `@pytest.mark.integration` itself.

A miss cannot hide in the unit tier: while one of its tests runs, starting a process
(subprocess, multiprocessing) or opening a Zenoh session fails the test with a message to mark
it (`pytest_runtest_protocol` below), and tests/test_tiers.py checks the rule itself, that no
unit test uses a process fixture, and that `SLOW` names only tests that exist.
"""

from __future__ import annotations

import dis
import importlib
import inspect
import sys
import types
from pathlib import Path

import pytest

from runs import run_short  # noqa: E402


@pytest.fixture(scope="session")
def short_run(tmp_path_factory):
    """The shortened reference study (2 workers, seed 0), run once per test session."""
    run_dir = tmp_path_factory.mktemp("runs") / "short"
    return run_dir, run_short(run_dir)


@pytest.fixture(scope="session")
def final_choice_run(tmp_path_factory):
    """The reference study with final_candidates=6, final_pruned=true and final_episodes=6,
    which act only on the final evaluation, run once per test session."""
    run_dir = tmp_path_factory.mktemp("runs") / "candidates"
    return run_dir, run_short(run_dir, extra=("--set", "final_candidates=6", "--set", "final_pruned=true",
                                              "--set", "final_episodes=6"))


# --- the tiers ---------------------------------------------------------------------------------

TESTS_DIR = Path(__file__).resolve().parent

# A name that resolves to one of these modules (or to anything defined in them) is a process or
# transport entry point.
TRANSPORT_MODULES = {"subprocess", "multiprocessing", "socket", "zenoh", "selenium", "urllib.request",
                     "http.client", "docker"}
# The coaegis (and aiohttp) objects that start processes or open sessions and sockets.
TRANSPORT_OBJECTS = (
    "coaegis.services.bus:Bus",
    "coaegis.services.runtime:open_bus",
    "coaegis.services.launcher.local:run_local",
    "coaegis.services.launcher.supervisor:Supervisor",
    "coaegis.services.launcher.supervisor:Child",
    "coaegis.services.study.runner:Job",
    "coaegis.services.study.runner:execute",
    "coaegis.services.router.embedded",
    "coaegis.services.loadgen.service",
    "aiohttp.web:TCPSite",
    "aiohttp.web:run_app",
    "aiohttp:ClientSession",
)
# In-process but slow: above ~1.3 s in every `--durations` run of the unit tier on two cores
# shared with other work (load 7-15), about 0.5 s or more idle; mostly training and simulation.
# Node ids (one without its [params] covers every case); tests/test_tiers.py fails if an entry no
# longer names a test.
SLOW = (
    "tests/test_glider_inplace.py::test_a_worker_builds_its_models_once_and_its_results_do_not_change",
    "tests/test_loadgen.py::test_fragments_are_accepted_and_episodes_carry_the_synthetic_return",
    "tests/test_cores.py::test_a_worker_answers_a_long_evaluation_in_blocks_the_optimiser_takes_one_by_one",
    "tests/test_cores.py::test_lost_worker_slots_are_reassigned_and_the_batch_completes",
    "tests/test_cores.py::test_a_prune_waits_until_the_policy_keeps_some_components_designs_alive",
    "tests/test_cores.py::test_final_phase_fix_trains_on_the_survivors_mean_after_the_last_prune",
    "tests/test_cores.py::test_paper_schedule_prunes_where_the_paper_shows_it",
    "tests/test_cores.py::test_outer_weights_raw_reaches_the_mixture_and_changes_its_path_not_its_schedule",
    "tests/test_cores.py::test_final_phase_choose_fixes_the_best_of_the_survivors_mean_and_draws_after_the_last_prune",
    "tests/test_cores.py::test_a_shortened_last_round_lands_exactly_on_total_steps",
    "tests/test_glider_env.py::test_trimmed_glide_settles_at_the_wing_polars_glide_ratio",
    "tests/test_glider_env.py::test_design_space_is_stable_at_rest_in_a_glide_and_under_random_commands",
    "tests/test_ppo.py::test_ppo_learns_design_conditioned_reaching",
    "tests/test_ppo.py::test_flat_buffer_adam_and_clip_equal_per_tensor_ones_to_the_bit",
    "tests/test_cores.py::test_learner_refuses_fragments_without_a_round_of_the_wrong_shape_and_early_updates",
    "tests/test_cores.py::test_learner_batch_does_not_depend_on_the_worker_split",
    "tests/test_cores.py::test_an_episode_budget_gives_fewer_components_more_batches",
    "tests/test_glider_env.py::test_a_thermal_core_climbs_a_circling_glider",
    "tests/test_smd.py::test_batch_equals_single_slot_runs",
    "tests/test_report.py::test_ppf_report_draws_critical_speeds_root_locus_and_the_pairwise_grid",
    "tests/test_report.py::test_glider_runs_are_drawn_over_the_maps_of_analyse_glider_grid",
)


def _resolve(spec: str):
    module, _, attr = spec.partition(":")
    try:
        obj = importlib.import_module(module)
        return getattr(obj, attr) if attr else obj
    except (ImportError, AttributeError):
        return None


_TRANSPORT_IDS: set[int] | None = None


def _transport_ids() -> set[int]:
    global _TRANSPORT_IDS
    if _TRANSPORT_IDS is None:
        _TRANSPORT_IDS = {id(o) for o in map(_resolve, TRANSPORT_OBJECTS) if o is not None}
    return _TRANSPORT_IDS


def _module_name(obj) -> str:
    return obj.__name__ if isinstance(obj, types.ModuleType) else (getattr(obj, "__module__", None) or "")


def _in_transport_module(name: str) -> bool:
    return any(name == m or name.startswith(m + ".") for m in TRANSPORT_MODULES)


def _is_local(obj) -> bool:
    """Defined in a module under tests/ (a test module, conftest or one of the helpers)."""
    mod = obj if isinstance(obj, types.ModuleType) else sys.modules.get(_module_name(obj))
    path = getattr(mod, "__file__", None)
    return path is not None and Path(path).resolve().parent == TESTS_DIR


def _codes(code: types.CodeType):
    yield code
    for const in code.co_consts:
        if isinstance(const, types.CodeType):  # lambdas, inner functions, comprehensions
            yield from _codes(const)


def _imports(code: types.CodeType) -> list[tuple[str, list[str]]]:
    """The imports inside a function: (module, names taken from it by `from module import ...`)."""
    found: list[tuple[str, list[str]]] = []
    for instruction in dis.get_instructions(code):
        if instruction.opname == "IMPORT_NAME":
            found.append((instruction.argval, []))
        elif instruction.opname == "IMPORT_FROM" and found:
            found[-1][1].append(instruction.argval)
    return found


def _local_module(name: str) -> types.ModuleType | None:
    if not (TESTS_DIR / f"{name}.py").is_file():
        return None
    return sys.modules.get(name) or importlib.import_module(name)


def _imported_entry_point(module: str, taken: list[str], names: set[str], seen: set[int]):
    """`import module` or `from module import taken` in a function that also loads `names`."""
    if _in_transport_module(module):
        return True
    if (local := _local_module(module)) is not None:
        if not taken:
            return _entry_point(local, names, seen)
        for attr in taken:
            if attr in vars(local) and (hit := _entry_point(vars(local)[attr], set(), seen)):
                return hit
        return None
    specs = set(TRANSPORT_OBJECTS)
    return True if module in specs or any(f"{module}:{attr}" in specs or f"{module}.{attr}" in specs
                                          for attr in taken or names) else None


_REACHES: dict[int, str | None] = {}


def reaches_transport(obj, _seen: set[int] | None = None) -> str | None:
    """What process or transport entry point `obj` (a function or class) reaches, or None."""
    obj = inspect.unwrap(obj)
    key = id(obj)
    if key in _REACHES:
        return _REACHES[key]
    seen = set() if _seen is None else _seen
    if key in seen:  # recursion in progress: what it reaches is found by the outer call
        return None
    seen.add(key)
    found = None
    if isinstance(obj, type):
        for value in vars(obj).values():
            value = getattr(value, "__func__", None) or getattr(value, "fget", None) or value
            if inspect.isfunction(value) and (found := reaches_transport(value, seen)):
                found = f"{obj.__name__}.{found}"
                break
    elif (code := getattr(obj, "__code__", None)) is not None:
        codes = list(_codes(code))
        names = set().union(*(c.co_names for c in codes))
        namespace = getattr(obj, "__globals__", {})
        for name in sorted(names):
            if name in namespace and (hit := _entry_point(namespace[name], names, seen)):
                found = name if hit is True else f"{name} -> {hit}"
                break
        else:
            for module, taken in (i for c in codes for i in _imports(c)):
                if hit := _imported_entry_point(module, taken, names, seen):
                    found = f"import {module}" if hit is True else f"import {module} -> {hit}"
                    break
    if _seen is None or found:
        _REACHES[key] = found
    return found


def _entry_point(value, names: set[str], seen: set[int]):
    """True if `value` is an entry point, the chain to one if it leads to one, else None."""
    if id(value) in _transport_ids() or _in_transport_module(_module_name(value)):
        return True
    if isinstance(value, types.ModuleType):  # `mod.attr` loads both names: check mod's attrs
        for attr in sorted(names):
            member = vars(value).get(attr)  # (not getattr: no module __getattr__ side effects)
            if member is not None and not isinstance(member, types.ModuleType) and \
                    (hit := _entry_point(member, set(), seen)):
                return attr if hit is True else f"{attr} -> {hit}"
        return None
    if (inspect.isfunction(value) or isinstance(value, type)) and _is_local(value):
        return reaches_transport(value, seen)
    return None


def fixture_functions(item) -> dict[str, list]:
    """The fixtures `item` uses (directly or through other fixtures) that are defined under tests/."""
    info = getattr(item, "_fixtureinfo", None)
    return {name: local for name, defs in (info.name2fixturedefs.items() if info is not None else ())
            if (local := [d.func for d in defs if _is_local(d.func)])}


def integration_reason(item) -> str | None:
    """Why `item` belongs to the integration tier, or None for the unit tier."""
    if item.get_closest_marker("integration") is not None:
        return "marked"
    if any(item.nodeid == s or item.nodeid.startswith((s + "[", s + "::")) for s in SLOW):
        return "slow"
    function = getattr(item, "function", None)
    if function is not None and (hit := reaches_transport(function)):
        return f"reaches {hit}"
    for name, functions in fixture_functions(item).items():
        for func in functions:
            if hit := reaches_transport(func):
                return f"fixture {name} reaches {hit}"
    return None


# Every test collected, also those `-m` then deselects: nodeid -> (why integration or None, the
# fixtures it uses). For tests/test_tiers.py, which sees the whole suite even in the unit tier.
COLLECTED: dict[str, tuple[str | None, dict[str, list]]] = {}


def pytest_collection_modifyitems(config, items):
    # (conftest hooks run before the -m deselection, so it sees the markers added here)
    for item in items:
        reason = integration_reason(item)
        COLLECTED[item.nodeid] = (reason, fixture_functions(item))
        if reason is not None and reason != "marked":
            item.add_marker(pytest.mark.integration)


def _refuse(what: str):
    def refused(*args, **kwargs):
        raise RuntimeError(f"this test is in the unit tier but {what}: mark it @pytest.mark.integration, or "
                           f"classify it in tests/conftest.py (see its docstring)")
    return refused


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """While a test of the unit tier is set up, run and torn down, starting a process or opening a
    Zenoh session raises: a test the rule above misses fails, in either tier, instead of making
    the unit tier slow or flaky."""
    if item.get_closest_marker("integration") is not None:
        return (yield)
    mp = pytest.MonkeyPatch()
    try:
        import subprocess
        mp.setattr(subprocess.Popen, "_execute_child", _refuse("starts a process"))
        import multiprocessing.process
        mp.setattr(multiprocessing.process.BaseProcess, "start", _refuse("starts a process"))
        try:
            import zenoh
        except ImportError:
            pass
        else:
            mp.setattr(zenoh, "open", _refuse("opens a Zenoh session"))
        return (yield)
    finally:
        mp.undo()
