"""What answering an evaluation block by block costs (prints a table).

A rollout worker flies its share of an evaluation request in blocks of eval_block(n_env) items
(at least 128), each with the network on a batch of the block's size, and sends each block's
results as soon as they are in: the optimiser and the learner then see a long evaluation
progress (docs/architecture.md, "A long evaluation is progress, not a stall"). Before, it flew
the whole share in one pass. This times both on one core with the case preset's n_env and an
untrained policy (deterministic mean action), for shares of several sizes, and gives the time
of one block: how often a long evaluation shows progress.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/eval_blocks.py [--cases smd,ppf,glider] [--items 128,1024,4096]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from _common import load_average, machine_note, markdown_table  # noqa: E402
from coaegis.common.cases import get_case  # noqa: E402
from coaegis.common.config import build_config  # noqa: E402
from coaegis.services.learner.core import LearnerCore  # noqa: E402
from coaegis.services.rollout_worker.core import SimPool, WorkerCore, eval_block, evaluate_designs  # noqa: E402


def time_share(case_name: str, n_items: int) -> dict:
    config = build_config(case_name)
    case = get_case(case_name)
    worker = WorkerCore("w", config, case)
    worker.handle_weights(LearnerCore(config, case).weights_message())
    rng = np.random.default_rng(0)
    space = case.design_space
    designs = space.lower + rng.random((n_items, space.dim)) * (space.upper - space.lower)
    seeds = np.arange(n_items, dtype=np.uint64)
    items = np.arange(n_items)
    sims = SimPool(case)
    t0 = time.perf_counter()
    whole, _ = evaluate_designs(case, worker.policy, designs, seeds, sims=sims)
    one_pass = time.perf_counter() - t0
    block = eval_block(config.algorithm.n_env)
    request = {"request": 1, "version": worker.policy_version, "incarnation": worker.incarnation,
               "designs": designs, "seeds": seeds, "assignment": {"w": items}}
    t0 = time.perf_counter()
    parts = [result["returns"] for result in worker.handle_eval(request)]  # the worker's own blocks
    blocks = time.perf_counter() - t0
    # the network's floats may differ in the last digits between batch sizes; the episodes agree
    agree = float(np.max(np.abs(np.concatenate(parts) - whole)) / max(1.0, float(np.max(np.abs(whole)))))
    n_blocks = len(parts)
    return {"case": case_name, "items": n_items, "block": block, "one_pass_s": one_pass, "blocks_s": blocks,
            "n_blocks": n_blocks, "per_block_s": blocks / n_blocks, "agree": agree}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default="smd,ppf,glider")
    p.add_argument("--items", default="128,1024,4096", help="share sizes (the glider takes only those <= 512)")
    args = p.parse_args()
    load = load_average()
    rows = []
    for case_name in args.cases.split(","):
        for n in (int(x) for x in args.items.split(",")):
            if case_name == "glider" and n > 512:
                continue  # a glider mission is 1024 control steps: half a minute per 128
            r = time_share(case_name, n)
            rows.append([r["case"], f"{r['items']:,}", str(r["block"]), f"{r['one_pass_s']:.2f}", f"{r['blocks_s']:.2f}",
                         f"{r['blocks_s'] / r['one_pass_s']:.2f}", f"{r['n_blocks']} x {r['per_block_s']:.2f}",
                         f"{r['agree']:.1e}"])
            print(" | ".join(rows[-1]), file=sys.stderr)
    print(markdown_table(["case", "items in the share", "block", "one pass (s)", "in blocks (s)", "blocks / one pass",
                          "blocks x s each", "max |difference| / max |return|"], rows))
    print()
    print(machine_note(load))


if __name__ == "__main__":
    main()
