"""A finished run's final choice made again among more designs: `coaegis evaluate --choose K`.

A gmm run's final choice scores each live component's mean design with the final policy (and,
with `final_candidates`, designs drawn from each component); a uniform run's scores N_design
Latin-hypercube designs of the whole space. Here the same kind of choice is made after the run,
from the distribution the policy was trained on: for gmm, what summary.json keeps of the final
mixture (each final component's mean and K designs drawn from its Gaussian, clipped to the
design space as the run clips); for uniform, the run's own best design and K Latin-hypercube
designs. `--choose-pruned` adds a gmm run's pruned components' means, where their prunes left
them (the run option final_pruned). Each candidate is flown on the same selection episodes by
the final policy. The selection episodes come from a seed stream of their own, so the fresh
episodes that then score the chosen design never repeat them and the fresh score carries no
winner's curse.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coaegis.common.cases import SELECTION_STREAM, CaseSpec, slot_seed
from coaegis.common.ppo import Policy


def draw_candidates(case: CaseSpec, summary: dict, mode: str, k: int, rng: np.random.Generator
                    ) -> list[tuple[str, int, np.ndarray]]:
    """(source, component id, design): gmm, each final component's clipped mean and its k draws;
    uniform, the run's best design and k Latin-hypercube designs (component -1, the whole space)."""
    space = case.design_space
    if mode == "uniform":
        return [("own", -1, space.from_mapping(summary["best_design"])),
                *(("candidate", -1, d) for d in space.latin_hypercube(k, rng))]
    out = []
    for c in summary["final_components"]:
        mean = space.from_mapping(c["mean"])
        out.append(("mean", int(c["id"]), space.clip(mean)))
        draws = rng.multivariate_normal(mean, np.asarray(c["cov"], np.float64), size=k)
        out += [("candidate", int(c["id"]), d) for d in space.clip(draws)]
    return out


def pruned_means(run_dir: str | Path, case: CaseSpec) -> list[tuple[str, int, np.ndarray]]:
    """("pruned", component id, clipped mean) for every component a gmm run pruned, its mean where
    the prune left it: from the last state of the run's distribution.jsonl (a pruned component's
    parameters are never updated again). Raises ValueError naming the file and what is wrong."""
    from coaegis.services.monitor.replay import read_states

    path = Path(run_dir) / "distribution.jsonl"
    try:
        components = read_states(run_dir)[-1]["components"]
        out = [("pruned", int(c["id"]), case.design_space.clip(np.asarray(c["mean"], np.float64)))
               for c in components if not c["live"]]
    except (OSError, IndexError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: no last distribution state with the components' means ({exc!r})") from None
    if any(d.shape != (case.design_space.dim,) or not np.isfinite(d).all() for *_, d in out):
        raise ValueError(f"{path}: a pruned component's mean is not {case.design_space.dim} finite numbers")
    return out


def selection_seeds(episodes: int, run_seed: int) -> np.ndarray:
    return np.array([slot_seed(run_seed, j, SELECTION_STREAM) for j in range(episodes)], np.uint64)


def choose_design(case: CaseSpec, policy: Policy, summary: dict, mode: str, k: int, episodes: int,
                  run_seed: int, pruned: list[tuple[str, int, np.ndarray]] = ()) -> dict:
    """Fly every candidate (draw_candidates, then `pruned`: pruned_means, as the run option
    final_pruned adds them) on the same `episodes` selection episodes and keep the best by mean
    return (a tie goes to the earlier candidate: a component's mean, or the uniform run's own
    best, precedes its draws, and the draws the pruned means). The draws do not depend on
    `pruned`, so a choice with and one without the pruned means fly the same other candidates
    on the same episodes. Returns the chosen design as a vector and every candidate with its
    selection return."""
    from coaegis.services.rollout_worker.core import evaluate_designs

    rng = np.random.default_rng(np.random.SeedSequence([run_seed, SELECTION_STREAM]))
    candidates = [*draw_candidates(case, summary, mode, k, rng), *pruned]
    seeds = selection_seeds(episodes, run_seed)
    designs = np.repeat(np.array([d for _, _, d in candidates]), episodes, axis=0)
    returns, _ = evaluate_designs(case, policy, designs, np.tile(seeds, len(candidates)))
    scores = returns.reshape(len(candidates), episodes).mean(axis=1)
    best = int(np.argmax(scores))  # the first of equals
    names = case.design_space.names
    return {"design": candidates[best][2],
            "candidates": [{"source": s, "component": c, "design": dict(zip(names, map(float, d))),
                            "selection_return": float(r)} for (s, c, d), r in zip(candidates, scores)],
            "chosen": best, "per_component": k, "selection_episodes": episodes}
