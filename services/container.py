"""What the coaegis container image runs: one service whose run configuration comes from
environment variables, and the health checks of docker-compose.yml.

    python -m coaegis.services.container learner|optimiser|worker [SERVICE OPTIONS]
    python -m coaegis.services.container certs DIR [coaegis certs OPTIONS]
    python -m coaegis.services.container health --connected-to PORT | --listening PORT | --http URL | --file PATH

`certs` makes the development credentials in DIR unless a complete set is there
(`coaegis certs DIR --if-missing`), then waits for SIGTERM: a one-shot container that exits
would end `docker compose up --abort-on-container-exit` at once.

The run configuration is built from the case preset and these variables (docker-compose.yml
passes them through from the host's environment or `.env`, with the defaults shown there):

| variable | meaning | default |
|---|---|---|
| `COAEGIS_CASE` | case preset: smd, ppf, glider | smd |
| `COAEGIS_SEED` | seed of every random stream | the preset's (0) |
| `COAEGIS_MODE` | gmm, uniform or fixed | the preset's (gmm) |
| `COAEGIS_DESIGN` | the design for mode fixed, e.g. `k=0.5,c=-0.2` | |
| `COAEGIS_TOTAL_STEPS` | total environment steps | the preset's |
| `COAEGIS_SET` | more overrides as `coaegis run --set`, space- or comma-separated: `algorithm.n_env=8 evaluation.n_eval=16` | |

Every service of a run must see the same values (the compose file gives them all one block).
The learner and the optimiser write the resolved configuration to RUN_DIR/config.toml, as
`coaegis run` does, and refuse a run directory that holds a different one; a worker keeps its
copy in a temporary file. Then the service starts with `--config` pointing at it.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

ROLES = ("learner", "optimiser", "worker")
COMMANDS = (*ROLES, "certs", "health")
ENV_FIELDS = (("COAEGIS_SEED", "seed", int), ("COAEGIS_MODE", "mode", str), ("COAEGIS_DESIGN", "design", str),
              ("COAEGIS_TOTAL_STEPS", "algorithm.total_steps", int))


def config_from_env(env=os.environ):
    """The RunConfig the COAEGIS_* variables describe (ConfigError naming the variable on a bad value)."""
    from coaegis.common.config import ConfigError, build_config
    from coaegis.services.cli import parse_set

    overrides = parse_set(env.get("COAEGIS_SET", "").replace(",", " ").split())
    for var, name, kind in ENV_FIELDS:
        value = env.get(var, "").strip()
        if value:
            try:
                overrides[name] = kind(value)
            except ValueError:
                raise ConfigError(f"{var}={value!r}: expected {kind.__name__}") from None
    case = env.get("COAEGIS_CASE", "").strip() or "smd"
    return build_config(case, overrides=overrides)


def _option(argv: list[str], name: str) -> str | None:
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(name + "="):
            return arg.split("=", 1)[1]
    return None


def write_config(role: str, argv: list[str], config) -> Path:
    from coaegis.common.atomic_io import atomic_write_text
    from coaegis.common.config import ConfigError, build_config, to_toml

    text = to_toml(config)
    run_dir = _option(argv, "--run-dir")
    if role in ("learner", "optimiser") and run_dir:
        path = Path(run_dir) / "config.toml"
        if path.exists():
            # the same run if the file reads to the same config, whichever spelling it has (a
            # run directory keeps the file it was started with)
            try:
                same = build_config(file=path) == config
            except ConfigError:
                same = False
            if not same:
                raise ConfigError(f"{path} holds another configuration: this run directory belongs to another "
                                  "study (choose another COAEGIS_RUN, or remove the directory)")
            return path
        atomic_write_text(path, text)
        return path
    fd, name = tempfile.mkstemp(prefix=f"coaegis-{role}-", suffix=".toml")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return Path(name)


def run_service(role: str, argv: list[str]) -> None:
    from coaegis.common.config import ConfigError

    if _option(argv, "--config") is not None:
        sys.exit("error: the run configuration comes from COAEGIS_* variables here; do not pass --config")
    try:
        config = config_from_env()
        path = write_config(role, argv, config)
    except (ConfigError, ValueError, OSError) as exc:
        sys.exit(f"error: {exc}")
    print(f"coaegis {role}: case={config.case} mode={config.mode} seed={config.seed} "
          f"total_steps={config.algorithm.total_steps} n_env={config.algorithm.n_env} (config {path})", file=sys.stderr,
          flush=True)
    from coaegis.services.cli import main as cli_main

    try:
        cli_main([role, *argv, "--config", str(path)])
    finally:
        if path.name.startswith(f"coaegis-{role}-"):  # a worker's private copy
            path.unlink(missing_ok=True)


# --- health checks ----------------------------------------------------------------------------

def _tcp_sockets():
    """(local port, remote port, state) of every TCP socket in this network namespace."""
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) > 3:
                yield int(parts[1].rsplit(":", 1)[1], 16), int(parts[2].rsplit(":", 1)[1], 16), parts[3]


def health(argv: list[str]) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m coaegis.services.container health",
                                description="exit 0 if healthy, 1 if not (for container health checks)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--connected-to", type=int, metavar="PORT",
                   help="an established TCP connection to a remote PORT exists (a client's link to the router)")
    g.add_argument("--listening", type=int, metavar="PORT", help="something listens on TCP PORT")
    g.add_argument("--http", metavar="URL", help="URL answers without a server error")
    g.add_argument("--file", metavar="PATH", help="PATH exists and is not empty")
    args = p.parse_args(argv)
    if args.file is not None:
        ok = Path(args.file).is_file() and Path(args.file).stat().st_size > 0
        what = f"the file {args.file}"
    elif args.connected_to is not None:
        ok = any(remote == args.connected_to and state == "01" for _, remote, state in _tcp_sockets())
        what = f"an established connection to port {args.connected_to}"
    elif args.listening is not None:
        ok = any(local == args.listening and state == "0A" for local, _, state in _tcp_sockets())
        what = f"a listener on port {args.listening}"
    else:
        import urllib.error
        import urllib.request

        what = f"an answer from {args.http}"
        try:
            with urllib.request.urlopen(args.http, timeout=3) as resp:
                ok = resp.status < 500
        except urllib.error.HTTPError as exc:
            ok = exc.code < 500
        except OSError:
            ok = False
    print(("healthy: " if ok else "unhealthy, missing: ") + what)
    return 0 if ok else 1


def certs_then_wait(argv: list[str]) -> None:
    import signal
    import threading

    from coaegis.services.router import certs

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda s, f: stop.set())
    certs.main([*argv, "--if-missing"])
    print("credentials ready; waiting for SIGTERM", file=sys.stderr, flush=True)
    while not stop.wait(1.0):
        pass


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        sys.exit(f"usage: python -m coaegis.services.container {{{','.join(COMMANDS)}}} [OPTIONS]\n\n{__doc__}")
    if argv[0] == "health":
        sys.exit(health(argv[1:]))
    if argv[0] == "certs":
        certs_then_wait(argv[1:])
        return
    run_service(argv[0], argv[1:])


if __name__ == "__main__":
    main()
