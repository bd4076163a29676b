"""A case's hooks in the services: its `coaegis analyse` command and its `coaegis report` figures.

The library (coaegis.common.cases) describes a case's physics and never imports a service. The
built-in cases' command-line analyses and report figures are services, so they are bound here,
by case name; a plugin case names its own as "module:function" strings in its CaseSpec
(`analysis`, `report_figures`), imported only when used.
"""

from __future__ import annotations

from typing import Callable


def _analyse_ppf(argv: list[str]) -> None:
    from coaegis.services.analysis_cli import analyse_ppf

    analyse_ppf(argv)


def _analyse_glider(argv: list[str]) -> None:
    from coaegis.services.analysis_cli import analyse_glider_command

    analyse_glider_command(argv)


def _ppf_figures(report, run) -> None:
    report.ppf(run)


def _glider_figures(report, run) -> None:
    report.glider(run)


_BUILT_IN_ANALYSES: dict[str, Callable[[list[str]], None]] = {"ppf": _analyse_ppf, "glider": _analyse_glider}
_BUILT_IN_FIGURES: dict[str, Callable] = {"ppf": _ppf_figures, "glider": _glider_figures}


def analysis_of(spec) -> Callable[[list[str]], None] | None:
    """`coaegis analyse CASE ARGS...`'s function(argv) for a CaseSpec, or None if it has none."""
    from coaegis.common.cases import load_hook

    if spec.origin == "built-in":
        return _BUILT_IN_ANALYSES.get(spec.name)
    return load_hook(spec.analysis) if spec.analysis else None


def report_figures_of(spec) -> Callable | None:
    """`coaegis report`'s function(report, run) adding a run's case figures, or None."""
    from coaegis.common.cases import load_hook

    if spec.origin == "built-in":
        return _BUILT_IN_FIGURES.get(spec.name)
    return load_hook(spec.report_figures) if spec.report_figures else None


def has_analysis(spec) -> bool:
    return spec.name in _BUILT_IN_ANALYSES if spec.origin == "built-in" else bool(spec.analysis)


def has_report_figures(spec) -> bool:
    return spec.name in _BUILT_IN_FIGURES if spec.origin == "built-in" else bool(spec.report_figures)
