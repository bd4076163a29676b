"""The `coaegis` command: run a study locally, or start one service of a distributed run."""

from __future__ import annotations

import argparse
import os
import sys

from coaegis.common.config import MODES, ConfigError, build_config

# command -> (module whose main(argv) runs it, one-line help)
SERVICES = {
    "worker": ("coaegis.services.rollout_worker.service", "start a rollout worker of a distributed run"),
    "learner": ("coaegis.services.learner.service", "start the learner of a distributed run"),
    "optimiser": ("coaegis.services.design_optimiser.service", "start the design optimiser of a distributed run"),
    "monitor": ("coaegis.services.monitor.cli", "watch a run's design distribution live (web dashboard or terminal)"),
    "report": ("coaegis.services.report.cli", "write paper-style figures of finished runs"),
    "evaluate": ("coaegis.services.report.evaluate", "fly finished runs' final designs on fresh episodes (fair comparison)"),
    "compare": ("coaegis.services.report.compare", "where two runs of one case part and what each decided (replicates?)"),
    "study": ("coaegis.services.study.cli", "run a seeds x modes grid of runs (resumable) and aggregate it"),
    "sweep": ("coaegis.services.sweep.cli", "train a fixed design at every grid point: the design space's ground truth"),
    "analyse": ("coaegis.services.analysis_cli", "a design's physics (ppf: critical speeds; glider: glide, roll, wing modes)"),
    "convert-checkpoints": ("coaegis.services.convert_checkpoints",
                            "convert a trusted run's pickled checkpoints (older coaegis) to the data-only format"),
    "cases": ("coaegis.services.cases_cli", "the cases this installation can run, built in or from plugins"),
    "router": ("coaegis.services.router.cli", "run a Zenoh router for a multi-machine cluster"),
    "certs": ("coaegis.services.router.certs", "generate a development CA, per-role certificates and passwords"),
    "loadgen": ("coaegis.services.loadgen.service", "many synthetic rollout workers (no simulator) for scale tests"),
}


def case_names() -> str:
    """The registry's case names, for help texts."""
    from coaegis.common.cases import available_cases

    return ", ".join(available_cases())


def parse_set(items: list[str]) -> dict:
    """--set key=value pairs; values parsed as TOML scalars (numbers, booleans, "strings", [lists])."""
    import tomllib

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected key=value")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value  # a bare word is a string
    return out


def add_env_options(p: argparse.ArgumentParser) -> None:
    """--env, --design-space and --episode-steps: co-design any design-conditioned Gymnasium env."""
    g = p.add_argument_group("any Gymnasium env (instead of CASE; docs/your_case.md)")
    g.add_argument("--env", metavar="PKG.MODULE:ENV_ID",
                   help="a Gymnasium env id; PKG.MODULE is imported first, so it may register the env")
    g.add_argument("--design-space", metavar="NAME=LO:HI[,...]",
                   help="the design parameters the env's reset(options={'design': {...}}) takes, with their bounds")
    g.add_argument("--episode-steps", type=int, metavar="N",
                   help="episode limit in steps (default: the env's max_episode_steps, or the case's own)")


def env_sets(p: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[str | None, list[str]]:
    """(the case, the --set items) that --env, --design-space and --episode-steps stand for: case
    gym with case_params.env and case_params.design_space. Exits through p.error on misuse."""
    from coaegis.common.cases import GYM_CASE
    from coaegis.common.config import toml_value

    sets = [] if args.episode_steps is None else [f"episode_steps={args.episode_steps}"]
    if args.env is None:
        if args.design_space is not None:
            p.error("--design-space goes with --env")
        return args.case, sets
    if args.case not in (None, GYM_CASE):
        p.error(f"give either CASE ({args.case}) or --env, not both")
    if not args.design_space:
        p.error("--env needs --design-space NAME=LO:HI[,NAME=LO:HI...]")
    return GYM_CASE, sets + [f"case_params.env={toml_value(args.env)}",
                             f"case_params.design_space={toml_value(args.design_space)}"]


def parse_case_args(p: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """argv parsed by p (which has a CASE argument and add_env_options), with `case` and `set`
    resolved from --env, --design-space and --episode-steps; p.error without a case."""
    args = p.parse_args(argv)
    args.case, env_items = env_sets(p, args)
    if args.case is None:
        p.error("the case is required (or --env ENV --design-space SPACE)")
    args.set = env_items + args.set
    return args


def cmd_run(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="coaegis run", description="run a co-design study on this machine")
    p.add_argument("case", nargs="?", help=f"case study: {case_names()} (coaegis cases lists them), or --env")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its checkpoints (same config, same run id)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="rollout worker processes (default: one per core)")
    p.add_argument("--seed", type=int)
    p.add_argument("--mode", choices=MODES)
    p.add_argument("--design", help="the design for --mode fixed, e.g. k=0.5,c=-0.2")
    p.add_argument("--total-steps", type=int)
    p.add_argument("--run-dir", help="run directory (default runs/<run-id>)")
    p.add_argument("--config", help="TOML file overriding the case preset")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config field, e.g. --set evaluation.n_eval=16 --set ppo.learning_rate=1e-3")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--insecure", action="store_true",
                   help="an open hub (a plain-TCP Zenoh peer any local process can join) instead of the "
                        "access-controlled loopback router with per-run credentials")
    add_env_options(p)
    args = p.parse_args(argv)
    if args.resume:
        return resume_run(args)
    args.case, env_items = env_sets(p, args)
    if args.case is None:
        p.error("the case is required (or --env ENV --design-space SPACE, or --resume RUN_DIR)")
    try:
        overrides = parse_set(env_items + args.set)
        options = {"seed": "seed", "mode": "mode", "design": "design", "total_steps": "algorithm.total_steps"}
        for option, name in options.items():  # --OPTION -> the field it sets
            if getattr(args, option) is not None:
                overrides[name] = getattr(args, option)
        config = build_config(args.case, file=args.config, overrides=overrides)
        if config.case != args.case:
            raise ConfigError(f"case: the config file says {config.case!r} but the command line says {args.case!r}")
        if args.workers < 1:
            raise ConfigError(f"--workers: must be >= 1 (got {args.workers})")
        case = config.case_spec()
        config.check_episode_limit(case.episode_steps)
        if config.mode == "fixed":
            case.parse_design(config.design)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from coaegis.services.launcher.local import run_local

    return run_local(config, args.workers, args.run_dir, progress=not args.no_progress, insecure=args.insecure)


def resume_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from coaegis.common.cases import env_import

    run_dir = Path(args.resume)
    env_import.named_by(run_dir / "config.toml")
    from coaegis.common.run_json import RunJsonError, read_run_id

    config_file = run_dir / "config.toml"
    try:
        if not config_file.is_file():
            raise ConfigError(f"no {config_file}")
        config = build_config(file=config_file)
        run_id = read_run_id(run_dir)
    except (ConfigError, OSError, RunJsonError) as exc:
        text = str(exc) if str(config_file) in str(exc) or "run.json" in str(exc) else f"{config_file}: {exc}"
        print(f"error: --resume {run_dir}: not a run directory ({text})", file=sys.stderr)
        return 2
    if (run_dir / "summary.json").exists():
        print(f"error: --resume {run_dir}: the run has already finished (summary.json exists)", file=sys.stderr)
        return 2
    from coaegis.common import checkpoint

    try:  # before any process starts: nothing trains on a checkpoint that is not read
        checkpoint.check_run_dir(run_dir)
    except checkpoint.CheckpointError as exc:
        print(f"error: --resume {run_dir}: {exc}", file=sys.stderr)
        return 2
    from coaegis.services.launcher.local import run_local

    return run_local(config, args.workers, run_dir, run_id=run_id, progress=not args.no_progress, resume=True,
                     insecure=args.insecure)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = ["run", *SERVICES]
    if not argv or argv[0] in ("-h", "--help"):
        lines = ["usage: coaegis {" + ",".join(commands) + "} ...", "",
                 "  run CASE     run a co-design study locally (optimiser, learner, workers as processes)"]
        lines += [f"  {name:<12} {help_text}" for name, (_, help_text) in SERVICES.items()]
        print("\n".join(lines))
        sys.exit(0 if argv else 2)
    command, rest = argv[0], argv[1:]
    if command == "run":
        sys.exit(cmd_run(rest))
    if command in SERVICES:
        import importlib

        try:
            module = importlib.import_module(SERVICES[command][0])
        except ModuleNotFoundError as exc:
            print(f"error: coaegis {command} is not available in this version ({exc.name})", file=sys.stderr)
            sys.exit(2)
        module.main(rest)
        return
    print(f"error: unknown command {command!r} (choose from {', '.join(commands)})", file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
    main()
