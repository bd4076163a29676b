"""docker-compose.yml without a Docker engine.

The compose file is validated (`docker-compose config` from Debian's docker-compose package,
and the compose specification's JSON schema through `jsonschema`, where they are installed),
then parsed and played the way the engine would: each service's own command, environment,
volumes, replicas, start order and health checks come from the file, interpolated with
`${VAR:-default}` like compose does. Each host of the cluster is a Linux network namespace on
a bridge in a namespace of the test's own (10.213.0.x addresses that exist only there; `router`
resolves through /etc/netns/NS/hosts): the router, the learner + design optimiser, each rollout
worker and the monitor. What the engine would do and this cannot, it emulates and says so:

* a named volume is a temporary directory and a bind mount is its host path; container paths in
  commands, environment values and bind-mounted config files are rewritten to them;
* the coaegis image's `python` / `coaegis` are this interpreter (the project is installed here);
* the router service's image is the official eclipse/zenoh (zenohd), which this machine does not
  have: it runs as `coaegis router --config FILE` with the same config file (zenohd's `-c FILE`).

A short study crosses the network and writes its summary into the `runs` volume; then again
with 50 ms added to everything the workers send, and the throughput cost is printed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

import yaml  # (a dev dependency: a broken install fails here, it does not skip)

import _netns  # noqa: E402
from _required import require  # noqa: E402
from _cluster import REPO, SHORT, Procs, wait_for  # noqa: E402

COMPOSE_FILE = REPO / "docker-compose.yml"
COMPOSE_SPEC = Path("/usr/lib/python3/dist-packages/compose/config/compose_spec.json")  # Debian's docker-compose
RUN = "cluster"
# A shortened study through the compose file's own variables (`COAEGIS_SET=... docker compose up`).
SETTINGS = {"COAEGIS_RUN": RUN, "COAEGIS_TOTAL_STEPS": str(SHORT["total_steps"]), "COAEGIS_MIN_WORKERS": "2",
            "COAEGIS_SET": " ".join(f"{k}={v}" for k, v in SHORT.items() if k != "total_steps")}
HOST_IDS = {"router": 1, "core": 2, "monitor": 3, "worker": 11}
RESULTS: dict[str, float] = {}


# --- the compose model ------------------------------------------------------------------------

_VAR = re.compile(r"\$(?:\$|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}"
                  r"|(?P<plain>[A-Za-z_][A-Za-z0-9_]*))")


def interpolate(value, env: dict):
    """Compose's variable substitution: $$, $VAR, ${VAR}, ${VAR:-default}, ${VAR-default}, ${VAR:?err}."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group("braced") or m.group("plain")
        op, arg = m.group("op"), m.group("arg") or ""
        present = name in env and (env[name] != "" or not (op or "").startswith(":"))
        if op in (":-", "-"):
            return env[name] if present else arg
        if op in (":?", "?") and not present:
            raise ValueError(f"compose: {name} {arg}")
        return env.get(name, "")

    return _VAR.sub(sub, value)


def load_compose(env: dict) -> dict:
    return interpolate(yaml.safe_load(COMPOSE_FILE.read_text()), env)


def start_order(services: dict) -> list[str]:
    order, seen = [], set()

    def visit(name: str) -> None:
        if name in seen:
            return
        seen.add(name)
        for dep in services[name].get("depends_on", {}) or {}:
            visit(dep)
        order.append(name)

    for name in services:
        visit(name)
    return order


class Volumes:
    """Named volumes as directories, bind mounts as host paths, and the path rewriting."""

    def __init__(self, root: Path):
        self.root = root

    def mounts(self, service: dict) -> list[tuple[str, Path]]:
        out = []
        for spec in service.get("volumes", []):
            source, target = spec.split(":")[:2]
            if source.startswith((".", "/")):
                host = (REPO / source).resolve()
            else:
                host = self.root / source
                host.mkdir(parents=True, exist_ok=True)
            out.append((target, host))
        return sorted(out, key=lambda m: -len(m[0]))

    @staticmethod
    def rewrite(text: str, mounts) -> str:
        for target, host in mounts:
            text = re.sub(rf"(?<![\w.-]){re.escape(target)}(?=/|\"|$|\s)", str(host), text)
        return text

    def translate(self, argv: list[str], env: dict, mounts, tmp: Path) -> tuple[list[str], dict]:
        argv = [self.rewrite(a, mounts) for a in argv]
        # A bind-mounted config file that names other mounts (router.json5 names /certs/...) is
        # read through a rewritten copy.
        for i, arg in enumerate(argv):
            path = Path(arg)
            if path.is_file() and path.suffix in (".json5", ".json") and any(path == h for _, h in mounts):
                copy = tmp / f"mounted-{path.name}"
                copy.write_text(self.rewrite(path.read_text(), mounts))
                argv[i] = str(copy)
        return argv, {k: self.rewrite(str(v), mounts) for k, v in env.items()}


def image_argv(service: dict, command: list[str]) -> list[str]:
    image = service.get("image", "")
    if image.startswith("eclipse/zenoh"):
        assert command[:1] in (["-c"], ["--config"]), f"router command {command}: expected zenohd -c FILE"
        return [sys.executable, "-m", "coaegis.services.cli", "router", "--config", command[1], *command[2:]]
    assert image.startswith("coaegis"), f"unknown image {image}"
    if command[0] == "python":
        return [sys.executable, *command[1:]]
    if command[0] == "coaegis":
        return [sys.executable, "-m", "coaegis.services.cli", *command[1:]]
    raise AssertionError(f"command {command}: expected python or coaegis")


def healthcheck_argv(service: dict) -> list[str] | None:
    test = (service.get("healthcheck") or {}).get("test")
    if not test:
        return None
    if test[0] == "CMD-SHELL":
        return ["sh", "-c", test[1]]
    assert test[0] == "CMD", test
    return image_argv({"image": "coaegis"}, test[1:]) if service.get("image", "").startswith("coaegis") else test[1:]


# --- validation -------------------------------------------------------------------------------

@pytest.mark.integration
def test_compose_file_is_valid():
    checked = []
    env = {**{k: v for k, v in os.environ.items() if k in ("PATH", "HOME")}, **SETTINGS}
    if shutil.which("docker-compose"):
        r = subprocess.run(["docker-compose", "-f", str(COMPOSE_FILE), "config"], capture_output=True, text=True,
                           env=env, timeout=60, cwd=REPO)
        assert r.returncode == 0, r.stderr
        resolved = yaml.safe_load(r.stdout)["services"]
        ours = load_compose(SETTINGS)["services"]
        assert set(resolved) == set(ours)
        for name, service in ours.items():  # our reading of the file is compose's
            assert resolved[name].get("command") == service.get("command"), name
            assert {k: str(v) for k, v in (resolved[name].get("environment") or {}).items()} == \
                {k: str(v) for k, v in (service.get("environment") or {}).items()}, name
        checked.append("docker-compose config")
    if COMPOSE_SPEC.exists():
        import jsonschema
        # The file names draft 2019-09 by an old URI that jsonschema does not recognise: say it here.
        jsonschema.Draft201909Validator(json.loads(COMPOSE_SPEC.read_text())).validate(load_compose({}))
        checked.append("compose-spec JSON schema")
    require("compose validation", None if checked else "neither docker-compose nor the compose spec schema is "
            "installed (apt-get install docker-compose)", "COAEGIS_SKIP_COMPOSE")
    print(f"compose file validated by: {', '.join(checked)}", file=sys.stderr)


def test_compose_file_declares_the_deployment():
    model = load_compose({})
    services = model["services"]
    assert set(services) == {"certs", "router", "design-optimiser", "learner", "rollout-worker", "monitor"}
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    assert any(v.endswith(":/etc/zenoh/router.json5:ro") and v.startswith("./deploy/zenoh/")
               for v in services["router"]["volumes"])
    assert "runs:/data" in services["learner"]["volumes"] and "runs" in model["volumes"]
    assert services["rollout-worker"]["deploy"]["replicas"] >= 1
    assert "container_name" not in services["rollout-worker"] and "ports" not in services["rollout-worker"]
    assert any(p.endswith(":8080") for p in services["monitor"]["ports"])
    assert "router" not in (services["rollout-worker"].get("depends_on") or {})  # workers retry instead
    # No service exits before the run ends (so --abort-on-container-exit means "when the run is over"):
    # the credentials service stays up, and everything waits for it to be healthy, not completed.
    assert "healthcheck" in services["certs"]
    for name, service in services.items():
        for dep, spec in (service.get("depends_on") or {}).items():
            assert spec["condition"] in ("service_started", "service_healthy"), (name, dep)
    env = services["learner"]["environment"]
    assert env["COAEGIS_CASE"] == "smd" and env["COAEGIS_SEED"] == "0"
    for name in ("design-optimiser", "learner", "rollout-worker", "monitor"):
        service = services[name]
        assert "healthcheck" in service and "restart" in service, name
        command = service["command"]
        assert command[command.index("--connect") + 1].startswith("tls/"), name  # the secure profile
        role = {"design-optimiser": "optimiser", "rollout-worker": "worker"}.get(name, name)
        assert command[command.index("--zenoh-config") + 1] == f"/certs/{role}.json5", name
        assert name == "monitor" or service["environment"] == services["learner"]["environment"], name


# --- the cluster ------------------------------------------------------------------------------

@pytest.fixture
def topology():
    require("network-namespace cluster tests", _netns.available(), "COAEGIS_SKIP_NETNS")
    topo = _netns.Topology()
    try:
        yield topo
    finally:
        topo.close()


ROUTER_PORT = 7447  # the router's TLS listener (deploy/zenoh/router.json5)


class Cluster:
    """The compose services as processes in namespaces."""

    def __init__(self, topo: _netns.Topology, tmp: Path, worker_delay_ms: float = 0.0):
        self.topo, self.tmp = topo, tmp
        self.model = load_compose(SETTINGS)
        self.services = self.model["services"]
        self.volumes = Volumes(tmp / "volumes")
        self.procs = Procs(tmp / "logs")
        self.placement: dict[str, list[str]] = {}  # service -> hosts (namespaces) of its replicas
        topo.add_host("router", HOST_IDS["router"])
        topo.add_host("core", HOST_IDS["core"])  # the learner and the design optimiser
        topo.add_host("monitor", HOST_IDS["monitor"])
        replicas = int(self.services["rollout-worker"].get("deploy", {}).get("replicas", 1))
        workers = [f"worker{i}" for i in range(replicas)]
        for i, w in enumerate(workers):
            topo.add_host(w, HOST_IDS["worker"] + i, delay_ms=worker_delay_ms)
        topo.set_hosts_file({"router": "router"})
        self.placement = {"router": ["router"], "design-optimiser": ["core"], "learner": ["core"],
                          "rollout-worker": workers, "monitor": ["monitor"], "certs": [None]}

    def argv_env(self, name: str, host: str | None):
        service = self.services[name]
        mounts = self.volumes.mounts(service)
        argv = image_argv(service, service["command"])
        argv, env = self.volumes.translate(argv, service.get("environment") or {}, mounts, self.tmp)
        return (self.topo.exec_argv(host, argv) if host else argv), env, mounts

    def up(self) -> None:
        """Start every replica of every service in dependency order, honouring each depends_on
        condition: service_started, service_healthy (its own health check passes),
        service_completed_successfully (it exited 0)."""
        done: set[str] = set()
        for name in start_order(self.services):
            for dep, spec in (self.services[name].get("depends_on") or {}).items():
                condition = (spec or {}).get("condition", "service_started")
                if (dep, condition) in done:
                    continue
                if condition == "service_completed_successfully":
                    assert self.procs.wait(dep, 60) == 0, self.procs.logs()
                elif condition == "service_healthy":
                    health = self.health(only=dep, deadline_s=60)
                    assert health and all(code == 0 for code in health.values()), (dep, health, self.procs.logs())
                done.add((dep, condition))
            for i, host in enumerate(self.placement[name]):
                argv, env, _ = self.argv_env(name, host)
                self.procs.start(self.label(name, i), argv, env=env)

    def label(self, name: str, i: int) -> str:
        return name if len(self.placement[name]) == 1 else f"{name}-{i + 1}"

    def health(self, deadline_s: float = 20.0, only: str | None = None) -> dict[str, int]:
        """Every service's own health check, run inside its namespace and retried (as the engine
        does) until it passes or `deadline_s` is over; returns the last exit code of each."""
        import threading

        out: dict[str, int] = {}

        def probe(label: str, argv: list[str], env: dict) -> None:
            end = time.monotonic() + deadline_s
            while True:
                r = subprocess.run(argv, capture_output=True, text=True, env={**os.environ, **env}, timeout=30)
                out[label] = r.returncode
                if r.returncode == 0 or time.monotonic() > end:
                    if r.returncode != 0:
                        print(f"health check {label}: {r.stdout.strip()} {r.stderr.strip()}", file=sys.stderr)
                    return
                time.sleep(1.0)

        threads = []
        for name, hosts in self.placement.items():
            check = healthcheck_argv(self.services[name])
            if check is None or (only is not None and name != only):
                continue
            for i, host in enumerate(hosts):
                _, env, mounts = self.argv_env(name, host)
                check_argv = [Volumes.rewrite(a, mounts) for a in check]
                argv = self.topo.exec_argv(host, check_argv) if host else check_argv
                threads.append(threading.Thread(target=probe, args=(self.label(name, i), argv, env)))
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=deadline_s + 40)
        return out

    def run_dir(self) -> Path:
        return self.volumes.root / "runs" / RUN


def run_cluster(topo, tmp_path, worker_delay_ms: float = 0.0) -> dict:
    cluster = Cluster(topo, tmp_path, worker_delay_ms)
    started = time.monotonic()
    try:
        cluster.up()
        learner_log = tmp_path / "logs" / "learner.log"
        try:
            wait_for(lambda: learner_log.exists() and "starting" in learner_log.read_text(errors="replace"),
                     60, "the learner to see the optimiser and two workers through the router")
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{cluster.procs.logs()}") from None
        health = cluster.health()
        # the round trip to the router from a worker's namespace and from one without added delay
        rtt = {host: topo.tcp_rtt(host, "router", ROUTER_PORT) for host in ("worker0", "monitor")}
        assert cluster.procs.wait("learner", 120) == 0, cluster.procs.logs()
        for label in ("design-optimiser", "rollout-worker-1", "rollout-worker-2"):
            assert cluster.procs.wait(label, 30) == 0, cluster.procs.logs()
        # The long-running services are still up; --abort-on-container-exit stops them now.
        assert all(cluster.procs.procs[n].poll() is None for n in ("certs", "router", "monitor")), cluster.procs.logs()
    finally:
        cluster.procs.stop_all()
    summary = json.loads((cluster.run_dir() / "summary.json").read_text())
    assert summary["total_steps"] == SHORT["total_steps"] and summary["workers"] == 2
    # Only benign rejections: a fragment answering a round re-sent after 5 s on a slow (loaded) machine.
    assert all(k.endswith("/duplicate") for k in summary["rejected_messages"]), summary["rejected_messages"]
    assert (cluster.run_dir() / "config.toml").exists() and (cluster.run_dir() / "distribution.jsonl").exists()
    # Each service's health check passed while the run was on (the monitor's needs its dashboard up).
    assert health and all(code == 0 for code in health.values()), health
    summary["test_wall_s"] = time.monotonic() - started
    summary["added_rtt_s"] = rtt["worker0"] - rtt["monitor"]
    return summary


@pytest.mark.integration
@pytest.mark.timeout(600)  # run_cluster's waits: dependencies 60 s, the start 60 s, health 60 s, the learner
# 120 s, three peers 30 s each
def test_cluster_runs_across_namespaces(topology, tmp_path):
    summary = run_cluster(topology, tmp_path)
    RESULTS["plain"] = summary["steps_per_s"]
    assert abs(summary["added_rtt_s"]) < 0.01  # the workers' links add nothing
    print(f"\ncluster over veth: {summary['steps_per_s']:.0f} steps/s (run {summary['wall_time_s']:.1f} s, "
          f"test {summary['test_wall_s']:.1f} s)", file=sys.stderr)


@pytest.mark.integration
@pytest.mark.timeout(600)  # as above
def test_cluster_with_50ms_worker_latency(topology, tmp_path):
    summary = run_cluster(topology, tmp_path, worker_delay_ms=50.0)
    RESULTS["latency"] = summary["steps_per_s"]
    # 50 ms on what a worker sends: one leg of every round trip (a loaded machine adds a little)
    assert 0.045 < summary["added_rtt_s"] < 0.1, summary["added_rtt_s"]
    base = RESULTS.get("plain")
    cost = f"; without: {base:.0f} steps/s, cost {100 * (1 - summary['steps_per_s'] / base):.0f}%" if base else ""
    print(f"\ncluster with +50 ms on worker links ({topology.latency_method()}): {summary['steps_per_s']:.0f} steps/s "
          f"(run {summary['wall_time_s']:.1f} s, test {summary['test_wall_s']:.1f} s){cost}", file=sys.stderr)
