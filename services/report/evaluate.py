"""`coaegis evaluate RUN_DIR [RUN_DIR ...]`: each finished run's final design, flown by its final
policy on fresh episodes that no optimiser saw.

A run's `best_eval_return` is the best of its candidates, scored on the very n_eval episodes
that chose it. In mode=uniform that is the maximum over N_design LHS designs, so the number is
biased upwards (the winner's curse); gmm scores its few live components and fixed its one
design. Flying every run's chosen design on the same fresh episodes (common random numbers:
the episode seeds depend only on `--seed` and the episode's index) gives numbers that compare
across modes and seeds. `--case-param FIELD=VALUE` flies them under changed case parameters,
e.g. runs trained with the ppf terminal penalty scored on the paper's reward. `--design` or
`--design-of RUN_DIR` flies each run's policy on another design than its own (a named design,
"name=value,..." or another run's best design): whether a policy flies a design well is then
told apart from whether the design is good. `--choose K` flies a run's policy on the design it
chooses among its own and K more from the distribution it trained on (services/report/choose.py);
`--choose-pruned` adds a gmm run's pruned components' means, as the run option final_pruned does.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tomllib
from pathlib import Path

import numpy as np
import torch

from coaegis.common import checkpoint as checkpoint_data
from coaegis.common.cases import REEVALUATION_STREAM, CaseSpec, slot_seed
from coaegis.common.config import ConfigError, RunConfig, config_from_dict
from coaegis.common.ppo import Policy, PPOLearner, policy_from_state


class EvaluateError(ValueError):
    """A run directory that cannot be re-evaluated; the message names the directory and why."""


def load_final_policy(run_dir: str | Path, case_params: dict | None = None) -> tuple[RunConfig, CaseSpec, Policy]:
    """The run's config, case and final policy (deterministic mean action), from
    config.toml and checkpoints/learner.pt (written at the end of every run). `case_params`
    replace fields of the run's own case parameters (config.case_params) for the case built."""
    from coaegis.common.cases import env_import

    run_dir = Path(run_dir)
    env_import.named_by(run_dir / "config.toml")
    try:
        config = config_from_dict(tomllib.loads((run_dir / "config.toml").read_text()))
    except (OSError, tomllib.TOMLDecodeError, ConfigError) as exc:
        raise EvaluateError(f"{run_dir}: no readable config.toml ({run_dir / 'config.toml'}: {exc})") from None
    if case_params:
        try:
            config = dataclasses.replace(config, case_params={**config.case_params, **case_params})
        except ConfigError as exc:
            raise EvaluateError(f"{run_dir}: --case-param: {exc}") from None
    case = config.case_spec()
    checkpoint = run_dir / "checkpoints" / "learner.pt"
    if not checkpoint.exists():
        raise EvaluateError(f"{run_dir}: no checkpoints/learner.pt (the run has not checkpointed)")
    try:
        state = checkpoint_data.load(checkpoint, "learner")
    except checkpoint_data.CheckpointError as exc:
        raise EvaluateError(str(exc)) from None
    space = case.design_space
    learner = PPOLearner(case.obs_dim, space.dim, case.act_dim, config.algorithm.n_env, config.ppo, total_updates=1)
    learner.load_state_dict(state["ppo"])
    return config, case, policy_from_state(learner.policy_state(), case.obs_dim, space.dim, case.act_dim, config.ppo)


def episode_seeds(episodes: int, seed: int = 0) -> np.ndarray:
    return np.array([slot_seed(seed, j, REEVALUATION_STREAM) for j in range(episodes)], np.uint64)


def best_design_of(run_dir: str | Path) -> dict:
    """The finished run's best design {name: value}, from its summary.json."""
    try:
        return dict(json.loads((Path(run_dir) / "summary.json").read_text())["best_design"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise EvaluateError(f"{run_dir}: not a finished run (summary.json with best_design: {exc})") from None


def prepare(run_dir: str | Path, case_params: dict | None = None, design: str | dict | None = None
            ) -> tuple[dict, RunConfig, CaseSpec, Policy, np.ndarray]:
    """Everything reevaluate needs from a finished run: (summary, config, case, final policy,
    the design to fly as a vector); raises EvaluateError naming the directory and what is
    missing. case_params: see load_final_policy. design: fly this design instead of the run's
    best, given as the case's design text ("name=value,..." or a named design) or as
    {name: value}; it must lie in the run's design space."""
    run_dir = Path(run_dir)
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        best = summary["best_design"]
    except (OSError, ValueError, KeyError) as exc:
        raise EvaluateError(f"{run_dir}: not a finished run (summary.json with best_design: {exc})") from None
    config, case, policy = load_final_policy(run_dir, case_params)
    try:
        vector = case.design_space.from_mapping(best)
    except (KeyError, ValueError) as exc:
        raise EvaluateError(f"{run_dir}: best_design does not fit the {config.case} design space ({exc})") from None
    if isinstance(design, str):
        try:
            vector = case.parse_design(design)
        except ValueError as exc:
            raise EvaluateError(f"{run_dir}: --design: {exc}") from None
    elif design is not None:
        try:
            vector = case.design_space.from_mapping(design)
        except (KeyError, ValueError) as exc:
            raise EvaluateError(f"{run_dir}: the design to fly does not fit its {config.case} design space "
                                f"({exc})") from None
        if not case.design_space.contains(vector):
            raise EvaluateError(f"{run_dir}: the design to fly, {_design_text(design)}, lies outside its "
                                f"{config.case} design space")
    return summary, config, case, policy, vector


def check_choosable(run_dir: str | Path, summary: dict, config: RunConfig) -> None:
    """--choose draws from a gmm run's final mixture or a uniform run's whole space; a fixed run
    trained on one design and has nothing to choose among."""
    if config.mode == "fixed":
        raise EvaluateError(f"{run_dir}: --choose needs a mode=gmm or mode=uniform run (a fixed run trained on "
                            "its one design)")
    if config.mode == "uniform":
        return
    components = summary.get("final_components")
    if not isinstance(components, list) or not components or not all(
            isinstance(c, dict) and {"id", "mean", "cov"} <= c.keys() for c in components):
        raise EvaluateError(f"{run_dir}: summary.json has no final_components (id, mean, cov) to draw from")


def check_prunable(run_dir: str | Path, config: RunConfig, case: CaseSpec) -> list:
    """--choose-pruned: a gmm run's pruned components' means (choose.pruned_means)."""
    from coaegis.services.report.choose import pruned_means

    if config.mode != "gmm":
        raise EvaluateError(f"{run_dir}: --choose-pruned needs a mode=gmm run (only a mixture prunes)")
    try:
        return pruned_means(run_dir, case)
    except ValueError as exc:
        raise EvaluateError(f"{run_dir}: --choose-pruned: {exc}") from None


def reevaluate(run_dir: str | Path, episodes: int = 64, seed: int = 0, seeds: np.ndarray | None = None,
               prepared: tuple | None = None) -> dict:
    """Fly the finished run's best design on `episodes` fresh episodes (or on the episodes of
    `seeds`, if given); returns the returns and their statistics. `prepared`: prepare(run_dir)'s
    result, if already made."""
    from coaegis.services.rollout_worker.core import evaluate_designs

    run_dir = Path(run_dir)
    summary, config, case, policy, design = prepared if prepared is not None else prepare(run_dir)
    seeds = episode_seeds(episodes, seed) if seeds is None else np.asarray(seeds, np.uint64)
    episodes = len(seeds)
    returns, lengths = evaluate_designs(case, policy, np.repeat(design[None], episodes, axis=0), seeds)
    std = float(returns.std(ddof=1)) if episodes > 1 else math.nan
    flown = dict(zip(case.design_space.names, map(float, design)))
    own = dict(summary["best_design"])
    return {"run": summary.get("run", run_dir.name), "path": str(run_dir), "case": config.case, "mode": config.mode,
            "seed": config.seed, "case_params": dict(config.case_params), "design": flown,
            "own_design": own, "flies_own_design": bool(np.allclose(design, case.design_space.from_mapping(own))),
            "optimiser_return": summary.get("best_eval_return"), "episodes": episodes, "mean": float(returns.mean()),
            "std": std, "sem": std / math.sqrt(episodes), "mean_length": float(lengths.mean()),
            "returns": returns.tolist()}


def cached_reevaluate(run_dir: str | Path, cache: str | Path, episodes: int) -> dict:
    """reevaluate(run_dir, episodes) on episode seed set 0, cached as CACHE/<run dir name>.json and
    reused while the run id and the episode count match (a rerun run directory is flown again)."""
    from coaegis.common.atomic_io import atomic_write_text

    run_dir, cache = Path(run_dir), Path(cache)
    try:
        run_id = json.loads((run_dir / "summary.json").read_text())["run"]
    except (OSError, ValueError, KeyError) as exc:
        raise EvaluateError(f"{run_dir}: not a finished run (summary.json with run: {exc})") from None
    path = cache / f"{run_dir.name}.json"
    if path.exists():
        try:
            cached = json.loads(path.read_text())
        except ValueError:
            cached = {}  # a damaged cache entry is flown again, never trusted
        if cached.get("run") == run_id and cached.get("episodes") == episodes and "returns" in cached:
            return cached
    result = {**reevaluate(run_dir, episodes), "path": path_from(cache, run_dir)}
    cache.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(result) + "\n")
    return result


def path_from(folder: str | Path, run_dir: str | Path) -> str:
    """The run directory as a path relative to `folder`, where a record of it is written: a study
    or sweep directory keeps naming its runs when it is moved, committed or cloned elsewhere."""
    return os.path.relpath(Path(run_dir).resolve(), Path(folder).resolve())


def _design_text(design: dict) -> str:
    return ", ".join(f"{k}={v:.4g}" for k, v in design.items())


def table(results: list[dict]) -> str:
    """Markdown: one row per run, then the mean ± std over seeds of each mode's fresh-episode means."""
    lines = ["| run | mode | seed | design | optimiser's evaluation | fresh episodes: mean ± s.e. | std "
             "| mean length |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        # the optimiser scored the run's own design; another design flown has no such score
        mine = r.get("flies_own_design", True)
        opt = "–" if r["optimiser_return"] is None or not mine else f"{r['optimiser_return']:,.1f}"
        lines.append(f"| {r['run']} | {r['mode']} | {r['seed']} | {_design_text(r['design'])} | {opt} | "
                     f"{r['mean']:,.1f} ± {r['sem']:,.1f} | {r['std']:,.1f} | {r['mean_length']:.0f} |")
    modes = sorted({r["mode"] for r in results})
    lines += ["", "| mode | runs | fresh-episode mean, mean ± std over runs | optimiser's evaluation, mean over runs |",
              "|---|---|---|---|"]
    for mode in modes:
        rs = [r for r in results if r["mode"] == mode]
        means = np.array([r["mean"] for r in rs])
        spread = f" ± {means.std(ddof=1):,.1f}" if len(rs) > 1 else ""
        opts = [r["optimiser_return"] for r in rs
                if r["optimiser_return"] is not None and r.get("flies_own_design", True)]
        opt = f"{np.mean(opts):,.1f}" if opts else "–"
        lines.append(f"| {mode} | {len(rs)} | {means.mean():,.1f}{spread} | {opt} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="coaegis evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="finished run directories")
    p.add_argument("--episodes", type=int, default=64, help="fresh episodes per run (default 64)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episode set, shared by every run (default 0)")
    p.add_argument("--json", metavar="FILE", help="also write every return to FILE")
    p.add_argument("--case-param", action="append", default=[], metavar="FIELD=VALUE",
                   help="fly under this case parameter instead of the run's own (as --set case_params.FIELD)")
    other = p.add_mutually_exclusive_group()
    other.add_argument("--design", metavar="DESIGN",
                       help="fly each run's policy on this design instead of its own: name=value,... or a named "
                            "design of the case (e.g. the glider's feather)")
    other.add_argument("--design-of", metavar="OTHER_RUN",
                       help="fly each run's policy on the best design of this finished run instead of its own")
    other.add_argument("--choose", type=int, metavar="K",
                       help="choose the design to fly again by the run's policy, on selection episodes of their own, "
                            "among each final component's mean and K designs drawn from it (gmm) or the run's best "
                            "and K Latin-hypercube designs (uniform)")
    p.add_argument("--choose-episodes", type=int, metavar="N",
                   help="--choose: selection episodes per candidate (default: the run's n_eval)")
    p.add_argument("--choose-pruned", action="store_true",
                   help="--choose, gmm runs: also every pruned component's mean where its prune left it (from "
                        "distribution.jsonl), as the run option final_pruned does")
    args = p.parse_args(argv)
    if args.episodes < 2:
        p.exit(2, f"error: --episodes: must be >= 2 (got {args.episodes})\n")
    if args.choose is not None and args.choose < 1:
        p.exit(2, f"error: --choose: must be >= 1 (got {args.choose})\n")
    if args.choose_episodes is not None and (args.choose is None or args.choose_episodes < 1):
        p.exit(2, "error: --choose-episodes: needs --choose and must be >= 1\n")
    if args.choose_pruned and args.choose is None:
        p.exit(2, "error: --choose-pruned: needs --choose\n")
    from coaegis.services.cli import parse_set

    try:
        case_params = parse_set(args.case_param)
    except ConfigError as exc:
        p.exit(2, f"error: --case-param: {exc}\n")
    design = args.design
    if args.design_of is not None:
        try:
            design = best_design_of(args.design_of)
        except EvaluateError as exc:
            p.exit(2, f"error: --design-of: {exc}\n")
    torch.set_num_threads(1)
    # Every directory is checked before any is flown, so one bad directory costs no flying time
    # and the message lists all of them.
    prepared, pruned, errors = [], [], []
    for run in args.runs:
        try:
            prepared.append(prepare(run, case_params, design))
            if args.choose is not None:
                check_choosable(run, prepared[-1][0], prepared[-1][1])
            if args.choose_pruned:
                pruned.append(check_prunable(run, prepared[-1][1], prepared[-1][2]))
        except EvaluateError as exc:
            errors.append(str(exc))
    if errors:
        p.exit(2, "".join(f"error: {e}\n" for e in errors) + f"{len(errors)} of {len(args.runs)} run "
               "directories cannot be evaluated; nothing was flown\n")
    results = []
    for i, (run, ready) in enumerate(zip(args.runs, prepared)):
        choice = None
        if args.choose is not None:
            from coaegis.services.report.choose import choose_design

            summary, config, case, policy, _ = ready
            choice = choose_design(case, policy, summary, config.mode, args.choose,
                                   args.choose_episodes or config.evaluation.n_eval, config.seed,
                                   pruned[i] if args.choose_pruned else ())
            ready = (summary, config, case, policy, choice.pop("design"))
            picked = choice["candidates"][choice["chosen"]]
            print(f"chose {_design_text(picked['design'])} ({picked['source']}) of {len(choice['candidates'])} "
                  f"candidates: selection return {picked['selection_return']:,.1f}", file=sys.stderr)
        results.append(reevaluate(run, args.episodes, args.seed, prepared=ready))
        if choice is not None:
            results[-1]["choice"] = choice
        print(f"evaluated {results[-1]['run']}: {results[-1]['mean']:,.1f}", file=sys.stderr)
    if case_params:
        print(f"Flown with case parameters {case_params} in place of the runs' own.\n")
    if design is not None:
        source = f"the best design of {args.design_of}" if args.design_of is not None else args.design
        print(f"Each policy flown on {source} in place of its run's own best design.\n")
    if args.choose is not None:
        extra = ", and its pruned components' means," if args.choose_pruned else ""
        print(f"Each policy flown on the design it chose among its own and {args.choose} more drawn from the "
              f"distribution it trained on{extra} on {args.choose_episodes or 'n_eval'} selection episodes per "
              "candidate.\n")
    print(table(results))
    if args.json:
        folder = Path(args.json).parent
        Path(args.json).write_text(json.dumps([{**r, "path": path_from(folder, run)} for r, run in zip(results, args.runs)],
                                              indent=1))


if __name__ == "__main__":
    main()
