"""Design optimiser core: the outer loop of Algorithm 1.

It owns the design distribution (a Gaussian mixture in mode gmm, the whole space in mode
uniform, one design in mode fixed), the allocation of env slots to designs, and the
schedule: every N_inner policy versions an outer iteration ends; past the warm start it
updates the mixture on the episodes completed since the last update; every N_prune outer
iterations (past the warm start, while more than one component lives) it evaluates every
live component with N_eval fresh designs under the deterministic policy and prunes the
worst fraction, unless the policy is not yet ready for it (prune_min_length: it keeps no
component's designs alive for long; prune_min_return: no component's episodes earn enough),
when the prune is recorded as postponed. Then it samples new designs for
every slot.

Pure: the service shell feeds it episodes and evaluation results and asks the questions
below in order; it never waits or talks to the network itself.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from coaegis.common import messages
from coaegis.common.cases import EVAL_STREAM, CaseSpec, slot_seed
from coaegis.common.config import RunConfig
from coaegis.common.distribution_log import prune_record
from coaegis.common.mixture import GaussianMixture
from coaegis.common.prune_record import component_records, unresolved_pairs
from coaegis.common.partition import assign_slots


def respawned(rng: np.random.Generator, n_children_spawned: int) -> np.random.Generator:
    """A generator on rng's seed sequence that has already spawned n_children_spawned children
    (the count is read-only on a SeedSequence, so a new one is made); set its state next."""
    seq = rng.bit_generator.seed_seq
    again = np.random.SeedSequence(seq.entropy, spawn_key=seq.spawn_key, pool_size=seq.pool_size,
                                   n_children_spawned=int(n_children_spawned))
    return np.random.Generator(type(rng.bit_generator)(again))


class OptimiserCore:
    def __init__(self, config: RunConfig, case: CaseSpec):
        self.config, self.case, self.space = config, case, case.design_space
        self.mode = config.mode
        self.np_rng = np.random.default_rng(np.random.SeedSequence([config.seed, 1001]))
        self.torch_gen = torch.Generator().manual_seed(config.seed * 7919 + 1002)
        self.mixture: GaussianMixture | None = None
        if self.mode == "gmm":
            self.mixture = GaussianMixture(self.space, config.algorithm.n_design, self.np_rng,
                                           init_std_fraction=config.algorithm.init_std_fraction, lr=config.algorithm.design_lr,
                                           steps_per_update=config.algorithm.design_steps_per_update,
                                           weights=config.algorithm.outer_weights)
        elif self.mode == "fixed":
            self.fixed_design = case.parse_design(config.design)
        self.allocation: dict | None = None
        self.unclipped: np.ndarray | None = None  # the sampled designs of the current epoch, before clipping
        self.epoch = -1
        self.step = 0
        self.version = 0
        self.outer_iterations = 0
        self.n_updates = 0
        self.observed: list[dict] = []  # episodes of the current epoch already shown to monitors
        self.incarnation = ""  # the learner we answer
        self.ranking: list[dict] = []
        self.prune_events: list[dict] = []
        self.postponed_prunes: list[dict] = []  # evaluations whose episodes all ended too early for a prune
        self.prune_postponed = False  # the last prune evaluation postponed its prune
        self.recent = deque(maxlen=512)
        self.last_update: dict = {}
        self.eval_count = 0
        self.eval_steps = 0  # environment steps flown in evaluations (not training steps)
        self.evaluation: dict | None = None  # the request in flight and the results so far
        self.eval_batches: list = []  # earlier batches of an adaptive prune evaluation: (groups, {returns, lengths})
        self.final_report: dict | None = None
        self.choice: dict | None = None  # final_phase = "choose": the design chosen after the last prune
        self.evaluating = False
        self.finished = False

    # --- episodes ------------------------------------------------------------------------
    def episodes_of(self, req: dict) -> list[dict]:
        """The complete episodes the learner reports for the current epoch, each charged to the
        component (and the unclipped sample) that produced its slot's design."""
        if self.allocation is None or req["epoch"] != self.epoch:
            return []
        out = []
        for slot, index, ret, length in zip(req["episode_slots"].tolist(), req["episode_indices"].tolist(),
                                            req["episode_returns"].tolist(), req["episode_lengths"].tolist()):
            if slot >= self.config.algorithm.n_env:
                raise ValueError(f"episode of slot {slot} beyond n_env={self.config.algorithm.n_env}")
            out.append({"slot": slot, "index": index, "return": ret, "length": length,
                        "component": int(self.allocation["components"][slot])})
        return out

    def observe(self, episodes: list[dict]) -> None:
        """Keep the latest sampled designs and their returns for the distribution state."""
        for ep in episodes[len(self.observed):]:  # within an epoch the learner's list only grows
            self.recent.append({"design": self.allocation["designs"][ep["slot"]].tolist(), "return": ep["return"],
                                "component": ep["component"], "epoch": self.epoch})
        self.observed = episodes

    # --- the schedule ----------------------------------------------------------------------
    @property
    def past_freeze(self) -> bool:
        return self.step > self.config.freeze_steps

    @property
    def phase(self) -> str:
        if self.finished:
            return "finished"
        if self.evaluating:
            return "evaluating"
        if self.in_final_phase:
            return "final"
        return "codesign" if self.past_freeze and self.mode == "gmm" else "freeze"

    def needs_new_epoch(self, version: int) -> bool:
        """An outer iteration ends every N_inner policy versions (the first allocation is epoch 0)."""
        if self.allocation is None:
            return True
        if self.mode == "fixed":
            return False
        return version % self.config.algorithm.n_inner == 0 and version > self.allocation["valid_from_version"]

    @property
    def in_final_phase(self) -> bool:
        """The prunes have left one component and final_phase fixes a design: its mean ("fix") or,
        once chosen, the best of its mean and draws ("choose"). Train on that design alone."""
        if not (self.mode == "gmm" and bool(self.prune_events) and self.mixture.n_live == 1):
            return False
        return self.config.evaluation.final_phase == "fix" or (self.config.evaluation.final_phase == "choose"
                                                               and self.choice is not None)

    def final_design_state(self) -> dict | None:
        """The final phase's one design for the distribution state, or None outside it: the design
        (space order), whether it is the survivor's mean or the chosen one, and from which step."""
        if not self.in_final_phase:
            return None
        chosen = self.choice is not None
        return {"design": self.final_phase_design().tolist(), "source": "chosen" if chosen else "mean",
                "since_step": int(self.choice["step"] if chosen else self.prune_events[-1]["step"])}

    def final_phase_design(self) -> np.ndarray:
        """The one design of the final phase: the chosen one, or the survivor's mean (clipped)."""
        if self.choice is not None:
            return np.array([self.choice["design"][n] for n in self.space.names])
        (survivor,) = self.mixture.live_ids
        return self.space.clip(np.array(self.mixture.components()[survivor]["mean"]))

    def choice_due(self) -> bool:
        """final_phase = "choose": the last prune has left one component and no design is chosen yet."""
        return (self.mode == "gmm" and self.config.evaluation.final_phase == "choose" and bool(self.prune_events)
                and self.mixture.n_live == 1 and self.choice is None)

    def end_outer_iteration(self, step: int, version: int, episodes: list[dict]) -> dict:
        """Update the mixture on the episodes of the iteration that just ended (past the warm start)."""
        self.step, self.version = step, version
        self.outer_iterations += 1
        info = {"stepped": False, "reason": "warm start" if not self.past_freeze else None}
        if self.in_final_phase:
            info = {"stepped": False, "reason": "final phase: the survivor's mean design is fixed"}
        elif self.mode == "gmm" and self.past_freeze:
            eps = sorted(episodes, key=lambda e: (e["slot"], e["index"]))
            if eps:
                slots = np.array([e["slot"] for e in eps])
                comps = np.array([e["component"] for e in eps])
                info = self.mixture.update(comps, self.unclipped[slots], np.array([e["return"] for e in eps]))
            else:
                info = {"stepped": False, "reason": "no complete episodes"}
            if info.get("stepped"):
                self.n_updates += 1
        self.last_update = info
        return info

    def prune_due(self) -> bool:
        return (self.mode == "gmm" and self.past_freeze and self.mixture.n_live > 1
                and self.outer_iterations % self.config.algorithm.n_prune == 0)

    def new_allocation(self, version: int) -> dict:
        """Sample a design for every slot from its component (gmm), by LHS (uniform) or the fixed one."""
        n = self.config.algorithm.n_env
        if self.in_final_phase:
            (survivor,) = self.mixture.live_ids
            components = np.full(n, survivor, np.int32)
            designs = np.repeat(self.final_phase_design()[None], n, axis=0)
            unclipped = designs
        elif self.mode == "gmm":
            components = self.mixture.allocate(n).astype(np.int32)
            unclipped, designs = self.mixture.sample(components, self.torch_gen)
        elif self.mode == "uniform":
            components = np.full(n, -1, np.int32)
            designs = self.space.latin_hypercube(n, self.np_rng)
            unclipped = designs
        else:
            components = np.full(n, -1, np.int32)
            designs = np.repeat(self.fixed_design[None], n, axis=0)
            unclipped = designs
        self.epoch += 1
        self.unclipped = unclipped
        self.version = version
        self.allocation = messages.allocation(epoch=self.epoch, valid_from_version=version,
                                              designs=designs.astype(np.float64), components=components)
        self.observed = []
        return self.allocation

    # --- evaluation ------------------------------------------------------------------------
    def _eval_seeds(self, n: int) -> np.ndarray:
        """Common random numbers: the j-th design of every candidate meets the same episode seed."""
        return np.array([slot_seed(self.config.seed, j, EVAL_STREAM, self.eval_count) for j in range(n)], np.uint64)

    def start_evaluation(self, workers: list[str], final: bool = False) -> dict:
        """Build the evaluation request: N_eval fresh designs per live component (and, at the end,
        each component's mean design and its final_candidates designs, and with final_pruned each
        pruned component's mean, each on final_episodes episodes), spread evenly over the live workers."""
        n_eval, n_candidates = self.config.evaluation.n_eval, self.config.evaluation.final_candidates
        n_final = self.config.evaluation.final_episodes or n_eval  # episodes per candidate of the final choice
        groups: list[tuple[str, int, np.ndarray]] = []  # (what, component, designs)
        if self.mode == "gmm":
            for c in self.mixture.live_ids:
                _, designs = self.mixture.sample(np.full(n_eval, c), self.torch_gen)
                groups.append(("samples", c, designs))
                if final:
                    mean = self.space.clip(np.array(self.mixture.components()[c]["mean"]))
                    groups.append(("mean", c, np.repeat(mean[None], n_final, axis=0)))
                    if self.choice is not None:  # chosen after the last prune: the policy has trained on it since
                        groups.append(("chosen", c, np.repeat(self.final_phase_design()[None], n_final, axis=0)))
                    elif n_candidates:  # drawn only when asked, so that a run without them keeps its draws
                        _, candidates = self.mixture.sample(np.full(n_candidates, c), self.torch_gen)
                        groups += [("candidate", c, np.repeat(d[None], n_final, axis=0)) for d in candidates]
            if final and self.config.evaluation.final_pruned:  # never with final_phase=choose (RunConfig refuses it)
                # each pruned component's mean where its prune left it, judged again by the final policy
                groups += [("pruned", k["id"], np.repeat(self.space.clip(np.array(k["mean"]))[None], n_final, axis=0))
                           for k in self.mixture.components() if not k["live"]]
        elif self.mode == "uniform":
            for c, d in enumerate(self.space.latin_hypercube(self.config.algorithm.n_design, self.np_rng)):
                groups.append(("mean", c, np.repeat(d[None], n_final, axis=0)))
        else:
            groups.append(("mean", 0, np.repeat(self.fixed_design[None], n_final, axis=0)))
        self.eval_batches = []
        return self._request(groups, workers, "final" if final else "prune")

    def start_choice(self, workers: list[str]) -> dict:
        """final_phase = "choose", after the last prune: the survivor's mean and final_candidates
        designs drawn from it, each on final_episodes episodes (common random numbers)."""
        n_final = self.config.evaluation.final_episodes or self.config.evaluation.n_eval
        (c,) = self.mixture.live_ids
        mean = self.space.clip(np.array(self.mixture.components()[c]["mean"]))
        _, drawn = self.mixture.sample(np.full(self.config.evaluation.final_candidates, c), self.torch_gen)
        groups = [("mean", c, np.repeat(mean[None], n_final, axis=0)),
                  *(("candidate", c, np.repeat(d[None], n_final, axis=0)) for d in drawn)]
        self.eval_batches = []
        return self._request(groups, workers, "choice")

    def finish_choice(self) -> dict:
        """Fix the best of the survivor's mean and its draws for the rest of the run."""
        names = self.space.names
        scored = [{"design": dict(zip(names, d[0].tolist())), "eval_return": r, "mean": what == "mean"}
                  for what, _, d, r in self._group_returns()]
        best = max(scored, key=lambda x: x["eval_return"])
        self.choice = {"step": self.step, "version": self.version, "component": self.mixture.live_ids[0],
                       "design": best["design"], "eval_return": best["eval_return"],
                       "episodes": len(self.evaluation["groups"][0][2]), "candidates": scored}
        self.evaluation, self.evaluating = None, False
        return self.choice

    def _request(self, groups: list[tuple[str, int, np.ndarray]], workers: list[str], kind: str) -> dict:
        designs = np.concatenate([g[2] for g in groups])
        # the j-th episode of every group meets the same seed (common random numbers)
        seeds = np.concatenate([self._eval_seeds(len(g[2])) for g in groups])
        self.eval_count += 1
        request = messages.eval_request(request=self.eval_count, version=self.version, incarnation=self.incarnation,
                                        designs=designs, seeds=seeds, assignment=assign_slots(workers, len(designs)))
        self.evaluation = {"request": request, "groups": groups, "kind": kind,  # prune, choice or final
                           "returns": np.full(len(designs), np.nan), "lengths": np.zeros(len(designs), np.int64),
                           "done": np.zeros(len(designs), bool)}
        self.evaluating = True
        return request

    def more_evaluation_needed(self) -> bool:
        """Adaptive prune evaluation (eval_max_batches > 1 or eval_max_episodes): another batch is
        due, within the cap, while some survivor-to-be is neither separated from nor equivalent to a
        component the prune would drop."""
        ev = self.evaluation
        flown = len(self.eval_batches) + 1
        if ev is None or ev["kind"] != "prune" or self.mode != "gmm" or flown >= self.eval_batch_cap():
            return False
        returns = self._group_arrays("samples")
        if self.unready_reasons({c: float(r.mean()) for c, r in returns.items()}):
            return False  # the prune will be postponed: more episodes would not change that
        n_drop = GaussianMixture.n_to_prune(len(returns), self.config.algorithm.prune_fraction)
        return bool(unresolved_pairs(returns, n_drop, self.config.evaluation.eval_z, self._eval_margin(returns)))

    def eval_batch_cap(self) -> int:
        """The most batches this prune evaluation may fly: eval_max_batches, raised by the episode
        budget eval_max_episodes to as many batches of n_eval per live component as it pays for."""
        by_budget = self.config.evaluation.eval_max_episodes // (self.mixture.n_live * self.config.evaluation.n_eval)
        return max(self.config.evaluation.eval_max_batches, by_budget)

    def _eval_margin(self, returns: dict[int, np.ndarray]) -> float:
        pooled = np.concatenate(list(returns.values()))
        pooled = pooled[np.isfinite(pooled)]
        return self.config.evaluation.eval_margin * float(pooled.std(ddof=1)) if pooled.size > 1 else 0.0

    def extend_evaluation(self, workers: list[str]) -> dict:
        """The next batch of a prune evaluation: N_eval new designs per live component on N_eval new
        episode seeds (shared by the components, as in the first batch)."""
        ev = self.evaluation
        self.eval_batches.append((ev["groups"], {"returns": ev["returns"], "lengths": ev["lengths"]}))
        groups = [("samples", c, self.mixture.sample(np.full(self.config.evaluation.n_eval, c), self.torch_gen)[1])
                  for c in self.mixture.live_ids]
        return self._request(groups, workers, "prune")

    def add_eval_result(self, result: dict) -> bool:
        ev = self.evaluation
        if ev is None or result["request"] != ev["request"]["request"]:
            return False
        expected = ev["request"]["assignment"].get(result["worker"])
        items = np.asarray(result["items"])
        # a worker answers its share block by block (each its own result), so any part of it is welcome
        if expected is None or not np.isin(items, expected).all() or np.unique(items).size != items.size:
            raise ValueError(f"worker {result['worker']} returned items it was not assigned")
        new = ~ev["done"][result["items"]]  # a result sent twice counts its steps once
        self.eval_steps += int(np.asarray(result["lengths"])[new].sum())
        ev["returns"][result["items"]] = result["returns"]
        ev["lengths"][result["items"]] = result["lengths"]
        ev["done"][result["items"]] = True
        return True

    def eval_items_done(self) -> int:
        """Items of the current evaluation request with a result: its progress."""
        return 0 if self.evaluation is None else int(self.evaluation["done"].sum())

    @property
    def evaluation_complete(self) -> bool:
        return self.evaluation is not None and bool(self.evaluation["done"].all())

    def missing_eval_workers(self) -> list[str]:
        ev = self.evaluation
        return sorted(w for w, items in ev["request"]["assignment"].items() if not ev["done"][items].all())

    def _group_returns(self) -> list[tuple[str, int, np.ndarray, float]]:
        ev, out, start = self.evaluation, [], 0
        for what, c, designs in ev["groups"]:
            out.append((what, c, designs, float(ev["returns"][start:start + len(designs)].mean())))
            start += len(designs)
        return out

    def _group_arrays(self, what: str, field: str = "returns") -> dict[int, np.ndarray]:
        """Each component's evaluation returns (or episode lengths) of one kind of group over every
        batch of this evaluation, batch after batch, each in episode-seed order."""
        out: dict[int, list] = {}
        ev = self.evaluation
        for groups, returns in [*((g, b[field]) for g, b in self.eval_batches), (ev["groups"], ev[field])]:
            start = 0
            for kind, c, designs in groups:
                if kind == what:
                    out.setdefault(c, []).append(returns[start:start + len(designs)])
                start += len(designs)
        return {c: np.concatenate(parts) for c, parts in out.items()}

    def survival(self) -> dict[int, float]:
        """Each live component's fraction of evaluation episodes that ran to the episode limit."""
        lengths = self._group_arrays("samples", "lengths")
        return {c: float((n >= self.case.episode_steps).mean()) for c, n in lengths.items()}

    def length_share(self) -> dict[int, float]:
        """Each live component's mean evaluation episode length, as a fraction of the episode limit."""
        lengths = self._group_arrays("samples", "lengths")
        return {c: float(n.mean() / self.case.episode_steps) for c, n in lengths.items()}

    def unready_reasons(self, scores: dict[int, float] | None = None,
                        shares: dict[int, float] | None = None) -> list[str]:
        """Why the policy is not yet ready for a prune, [] if it is (or no rule is set).
        prune_min_length: below it the policy ends every component's episodes early (crashes,
        divergences), and the ranking says more about how soon a design fails than about how well
        it can be flown. prune_min_return: a long episode may still end in a crash; below it no
        component's episodes earn what the user calls flying. scores, shares: each component's
        mean evaluation return and length_share(), if already computed."""
        reasons = []
        best_length = max((self.length_share() if shares is None else shares).values())
        if best_length < self.config.evaluation.prune_min_length:
            reasons.append(f"evaluation episodes lasted at most {100 * best_length:.0f}% of the limit on average, "
                           f"{100 * self.config.evaluation.prune_min_length:.0f}% needed")
        if self.config.evaluation.prune_min_return is not None:
            if scores is None:
                scores = {c: float(r.mean()) for c, r in self._group_arrays("samples").items()}
            best_return = max(scores.values())
            if best_return < self.config.evaluation.prune_min_return:
                reasons.append(f"the best component returned {best_return:,.1f} on average, "
                               f"{self.config.evaluation.prune_min_return:,.1f} needed")
        return reasons

    def finish_prune_evaluation(self) -> list[int]:
        """Rank the live components by evaluated mean return and prune the worst fraction, or
        postpone the prune (prune nothing) while the policy is not ready (unready_reasons)."""
        arrays = self._group_arrays("samples")
        scores = {c: float(r.mean()) for c, r in arrays.items()}
        self.ranking = [{"component": c, "eval_return": r} for c, r in sorted(scores.items(), key=lambda kv: -kv[1])]
        shares = self.length_share()
        lived = {"length_share": {str(c): f for c, f in shares.items()},
                 "survival": {str(c): f for c, f in self.survival().items()}}
        reasons = self.unready_reasons(scores, shares)
        self.prune_postponed = bool(reasons)
        if self.prune_postponed:
            self.postponed_prunes.append({"step": self.step, "version": self.version, **lived,
                                          "best_length_share": max(lived["length_share"].values()),
                                          "needed": self.config.evaluation.prune_min_length,
                                          "best_return": max(scores.values()),
                                          "needed_return": self.config.evaluation.prune_min_return,
                                          "reason": "; ".join(reasons),
                                          "eval_returns": {str(c): r for c, r in scores.items()}})
            self.evaluation, self.evaluating, self.eval_batches = None, False, []
            return []
        pruned = self.mixture.prune(scores, self.config.algorithm.prune_fraction, step=self.step)
        self.prune_events.append({"step": self.step, "version": self.version, "pruned": pruned,
                                  "survivors": self.mixture.live_ids,
                                  "eval_returns": {str(c): r for c, r in scores.items()}, **lived,
                                  "components": component_records(arrays, pruned),
                                  "batches": len(self.eval_batches) + 1,
                                  "unresolved": [list(p) for p in unresolved_pairs(
                                      arrays, len(pruned), self.config.evaluation.eval_z, self._eval_margin(arrays))]})
        self.evaluation, self.evaluating, self.eval_batches = None, False, []
        return pruned

    def finish_final_evaluation(self) -> dict:
        """The end-of-run report: live components with their evaluated returns, the designs drawn for
        the final choice (final_candidates) and the pruned components' means (final_pruned) with
        theirs, and the best design of all the candidates."""
        groups = self._group_returns()
        names = self.space.names
        components = []
        if self.mode == "gmm":
            comps = self.mixture.components()
            for c in self.mixture.live_ids:
                sample_r = next(r for w, k, _, r in groups if w == "samples" and k == c)
                mean_r = next(r for w, k, _, r in groups if w == "mean" and k == c)
                components.append({"id": c, "mean": dict(zip(names, comps[c]["mean"])), "cov": comps[c]["cov"],
                                   "eval_return": sample_r, "mean_eval_return": mean_r})
            candidates = [(dict(zip(names, self.space.clip(np.array(comps[c["id"]]["mean"])).tolist())),
                           c["mean_eval_return"]) for c in components]
            drawn = [{"component": k, "design": dict(zip(names, d[0].tolist())), "eval_return": r}
                     for w, k, d, r in groups if w == "candidate"]
            candidates += [(c["design"], c["eval_return"]) for c in drawn]
            pruned = [{"component": k, "design": dict(zip(names, d[0].tolist())), "eval_return": r}
                      for w, k, d, r in groups if w == "pruned"]
            candidates += [(c["design"], c["eval_return"]) for c in pruned]
            if self.choice is not None:  # the design chosen after the last prune is the run's, whatever the mean scores
                candidates = [(self.choice["design"], next(r for w, _, _, r in groups if w == "chosen"))]
        elif self.mode == "uniform":
            candidates = [(dict(zip(names, d[0].tolist())), r) for _, _, d, r in groups]
            centre = (self.space.lower + self.space.upper) / 2
            components.append({"id": -1, "mean": dict(zip(names, centre.tolist())),
                               "cov": np.diag(self.space.span**2 / 12).tolist(),
                               "eval_return": float(np.mean([r for _, r in candidates])),
                               "mean_eval_return": None})
        else:
            r = groups[0][3]
            candidates = [(dict(zip(names, self.fixed_design.tolist())), r)]
            components.append({"id": 0, "mean": candidates[0][0],
                               "cov": np.zeros((self.space.dim, self.space.dim)).tolist(),
                               "eval_return": r, "mean_eval_return": r})
        best_design, best_return = max(candidates, key=lambda c: c[1])
        evaluation = self.config.evaluation
        self.final_report = messages.final_report(
            components=components, best_design=best_design, best_eval_return=best_return, eval_steps=self.eval_steps,
            candidates=drawn if self.mode == "gmm" and evaluation.final_candidates and self.choice is None else None,
            pruned_candidates=pruned if self.mode == "gmm" and evaluation.final_pruned else None,
            choice=self.choice)
        self.evaluation, self.evaluating, self.finished = None, False, True
        return self.final_report

    # --- what the monitor sees -------------------------------------------------------------
    def distribution_state(self) -> dict:
        """The state to publish: a query, it changes nothing. Its recent_designs are those observed
        since the last take_recent(); the prunes so far are counted, their records are prune_records()."""
        if self.mode == "gmm":
            components = self.mixture.components()
        elif self.mode == "uniform":
            centre = (self.space.lower + self.space.upper) / 2
            cov = np.diag(self.space.span**2 / 12)
            components = [{"id": -1, "live": True, "mean": centre.tolist(), "cov": cov.tolist(),
                           "scale_tril": np.linalg.cholesky(cov).tolist(), "pruned_at": None}]
        else:
            zeros = np.zeros((self.space.dim, self.space.dim)).tolist()
            components = [{"id": 0, "live": True, "mean": self.fixed_design.tolist(), "cov": zeros,
                           "scale_tril": zeros, "pruned_at": None}]
        return messages.distribution(
            step=self.step, version=self.version, epoch=max(self.epoch, 0), phase=self.phase, mode=self.mode,
            space={"names": list(self.space.names), "lower": self.space.lower.tolist(),
                   "upper": self.space.upper.tolist(), "units": [p.unit for p in self.space.parameters]},
            components=components, ranking=self.ranking, n_prunes=len(self.prune_events),
            postponed_prunes=self.postponed_prunes, recent_designs=list(self.recent), n_updates=self.n_updates,
            final_design=self.final_design_state())

    def take_recent(self) -> list[dict]:
        """Drain the designs observed since the last call: a published state has shown them."""
        recent, self.recent = list(self.recent), deque(maxlen=512)
        return recent

    def prune_records(self, start: int = 0) -> list[dict]:
        """The prune events from the start-th on, each as its distribution.jsonl record."""
        return [prune_record(i, e) for i, e in enumerate(self.prune_events[start:], start=start)]

    def n_live(self) -> int:
        return self.mixture.n_live if self.mixture is not None else 1

    # --- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "mixture": self.mixture.state_dict() if self.mixture is not None else None,
            "np_rng": self.np_rng.bit_generator.state, "torch_gen": self.torch_gen.get_state(),
            "np_rng_spawned": self.np_rng.bit_generator.seed_seq.n_children_spawned,
            "allocation": self.allocation, "unclipped": self.unclipped, "epoch": self.epoch, "step": self.step,
            "version": self.version, "outer_iterations": self.outer_iterations, "n_updates": self.n_updates,
            "ranking": self.ranking, "prune_events": self.prune_events, "postponed_prunes": self.postponed_prunes,
            "eval_count": self.eval_count,
            "last_update": self.last_update, "eval_steps": self.eval_steps, "choice": self.choice,
        }

    def load_state_dict(self, state: dict) -> None:
        if self.mixture is not None:
            self.mixture.load_state_dict(state["mixture"])
        # Latin hypercubes draw from children spawned off the seed sequence, and how many were
        # spawned is not part of the generator's state: restore it too, or a resumed uniform run
        # would draw its first epochs' designs again. A checkpoint that lacks the count implies
        # it: one spawn per allocation drawn (uniform), the initial means' one (gmm), none (fixed).
        implied = {"uniform": state["epoch"] + 1, "gmm": 1}.get(self.mode, 0)
        self.np_rng = respawned(self.np_rng, state.get("np_rng_spawned", implied))
        self.np_rng.bit_generator.state = state["np_rng"]
        self.torch_gen.set_state(state["torch_gen"])
        for name in ("allocation", "unclipped", "epoch", "step", "version", "outer_iterations", "n_updates",
                     "ranking", "prune_events", "eval_count", "last_update"):
            setattr(self, name, state[name])
        # absent from checkpoints written without them: no evaluation steps counted, no prune
        # postponed, no design chosen (final_phase = "choose")
        self.eval_steps = state.get("eval_steps", 0)
        self.postponed_prunes = state.get("postponed_prunes", [])
        self.choice = state.get("choice")
        self.evaluation, self.evaluating, self.final_report, self.finished = None, False, None, False
        self.eval_batches = []
        self.observed = []
