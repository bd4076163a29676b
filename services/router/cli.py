"""`coaegis router`: a Zenoh router in this Python process, for clusters without Docker.

    coaegis router [--listen tcp/0.0.0.0:7447] [--config deploy/zenoh/router.json5] [--certs DIR]

Without --config it is an open router on plain TCP (trusted networks only). With the secure
profile (`--config deploy/zenoh/router.json5 --certs DIR`, DIR from `coaegis certs`) it listens
on TLS only, requires a client certificate signed by the CA and a role's user/password, and
applies the access-control rules of that file. It runs until SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

log = logging.getLogger("coaegis.router")
DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def router_config(config_file: str | None, listen: list[str], certs: str | None):
    """The router's zenoh.Config: the file (if any), then mode router, then --listen and --certs on top."""
    import zenoh

    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    if not config_file:
        # No multicast scouting unless a config file asks for it: routers are reached by address.
        conf.insert_json5("scouting/multicast/enabled", "false")
    if listen or not config_file:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen) or [DEFAULT_LISTEN]))
    if certs:
        d = Path(certs).resolve()
        missing = [n for n in ("ca.crt", "router.crt", "router.key", "passwords.txt") if not (d / n).is_file()]
        if missing:
            raise FileNotFoundError(f"--certs {certs}: missing {', '.join(missing)} (make them with `coaegis certs`)")
        for key, name in (("transport/link/tls/root_ca_certificate", "ca.crt"),
                          ("transport/link/tls/listen_certificate", "router.crt"),
                          ("transport/link/tls/listen_private_key", "router.key"),
                          ("transport/auth/usrpwd/dictionary_file", "passwords.txt")):
            conf.insert_json5(key, json.dumps(str(d / name)))
    return conf


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="coaegis router", description="run a Zenoh router until SIGTERM/SIGINT")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN}, or the config file's)")
    p.add_argument("--config", metavar="FILE", help="Zenoh JSON5 router config, e.g. deploy/zenoh/router.json5")
    p.add_argument("--certs", metavar="DIR",
                   help="take the TLS certificate, key, CA and password dictionary from DIR (`coaegis certs DIR`)")
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.INFO),
                        format="%(asctime)s router %(levelname)s %(message)s", stream=sys.stderr)
    import zenoh

    zenoh.init_log_from_env_or("warn")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda s, f: stop.set())
    try:
        conf = router_config(args.config, args.listen, args.certs)
        session = zenoh.open(conf)
    except Exception as exc:  # a bad file, a missing certificate, a port in use
        log.error("cannot start the router: %s", exc)
        sys.exit(1)
    endpoints = json.loads(conf.get_json("listen/endpoints"))
    log.info("router %s listening on %s; stop with SIGTERM or Ctrl-C", session.info.zid(), endpoints)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        log.info("stopping")
        session.close()


if __name__ == "__main__":
    main()
