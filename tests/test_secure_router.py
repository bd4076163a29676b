"""The secure profile against a real router: `coaegis router` with deploy/zenoh/router.json5 and
the credentials of `coaegis certs`, on loopback only.

TLS with client certificates, one user per role, and access control: refused clients, a
rollout worker and a monitor that try to do more than their job (a legitimate subscriber never
receives it), a plain-TCP client on the TLS port, and a short real run through the router in
client mode, each service with its own role's config, with the workers started before the
router to show that they wait for it. Every wait is bounded; every process and session is
closed by its fixture.
"""

from __future__ import annotations

import json
import os
import stat
import sys
import threading
import time
from pathlib import Path

import pytest

import zenoh  # (a broken install fails here, it does not skip)

from _cluster import (  # noqa: E402
    ROUTER_CONFIG, SHORT, Procs, free_port, no_retry, port_open, python, read_json5, wait_for, write_config,
)
from coaegis.services.bus import zenoh_config  # noqa: E402
from coaegis.services.router import certs as certs_mod  # noqa: E402

RUN = "acl"
QUIET_S = 2.0  # how long a denied message gets to (not) arrive after a permitted one did


@pytest.fixture(scope="module")
def creds(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    certs_mod.main([str(d)])
    return d


@pytest.fixture(scope="module")
def router(creds, tmp_path_factory):
    port = free_port()
    procs = Procs(tmp_path_factory.mktemp("router-logs"))
    try:
        procs.start("router", python() + ["coaegis.services.cli", "router", "--config", str(ROUTER_CONFIG),
                                          "--certs", str(creds), "--listen", f"tls/127.0.0.1:{port}"])
        wait_for(lambda: port_open("127.0.0.1", port) or procs.procs["router"].poll() is not None, 30, "the router")
        assert procs.procs["router"].poll() is None, procs.logs()
        yield f"tls/localhost:{port}"
    finally:
        procs.stop_all()


class Sessions:
    def __init__(self):
        self.open_ = []

    def __call__(self, endpoint: str, conf: dict | Path, tmp: Path | None = None):
        if isinstance(conf, dict):
            conf = write_config(tmp / f"conf-{len(self.open_)}.json5", conf)
        s = zenoh.open(zenoh_config([endpoint], None, "client", base_file=str(conf)))
        self.open_.append(s)
        return s

    def close(self):
        for s in reversed(self.open_):
            try:
                s.close()
            except Exception:
                pass


@pytest.fixture
def session(tmp_path):
    sessions = Sessions()
    yield lambda endpoint, conf: sessions(endpoint, conf, tmp_path)
    sessions.close()


class Inbox:
    """Keys received by a subscriber, thread-safe."""

    def __init__(self):
        self.keys: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, sample):
        with self.lock:
            self.keys.append(str(sample.key_expr))

    def has(self, key: str) -> bool:
        with self.lock:
            return key in self.keys


def routed(sender, key: str, inbox: Inbox, timeout: float = 10.0) -> None:
    """The positive control of a "never arrives" check: put a permitted probe on `key` until
    `inbox` (the subscriber the check will watch) has it, so routes are up before anything
    forged is sent, then let stragglers land and forget the probes."""
    deadline = time.monotonic() + timeout
    while not inbox.has(key):
        if time.monotonic() > deadline:
            pytest.fail(f"the permitted probe on {key} never arrived: routes are not up")
        sender.put(key, b"probe")
        time.sleep(0.1)
    time.sleep(0.3)
    with inbox.lock:
        inbox.keys.clear()


def role(creds: Path, name: str, fail_fast: bool = True) -> dict:
    conf = read_json5(creds / f"{name}.json5")
    return no_retry(conf) if fail_fast else conf


def test_certs_writes_secrets_0600_and_refuses_to_overwrite(creds, capsys):
    for name in ["ca.key", "router.key", "passwords.txt", *[f"{r}.json5" for r in certs_mod.ROLES],
                 *[f"{r}.key" for r in certs_mod.ROLES]]:
        assert stat.S_IMODE(os.stat(creds / name).st_mode) == 0o600, name
    users = dict(line.split(":", 1) for line in (creds / "passwords.txt").read_text().splitlines())
    assert sorted(users) == sorted(certs_mod.ROLES)
    assert len(set(users.values())) == 4 and all(len(p) >= 24 for p in users.values())
    for r in certs_mod.ROLES:
        assert read_json5(creds / f"{r}.json5")["transport"]["auth"]["usrpwd"] == {"user": r, "password": users[r]}
    with pytest.raises(SystemExit) as exc:
        certs_mod.main([str(creds)])
    assert exc.value.code == 2
    certs_mod.main([str(creds), "--if-missing"])  # a complete set: nothing to do, exit 0
    assert dict(line.split(":", 1) for line in (creds / "passwords.txt").read_text().splitlines()) == users


@pytest.mark.integration
def test_legitimate_role_connects(router, creds, session):
    s = session(router, role(creds, "worker"))
    assert len(s.info.routers_zid()) == 1


@pytest.mark.integration
@pytest.mark.parametrize("variant", ["nothing", "certificate_only", "password_only", "wrong_password",
                                     "wrong_user"])
def test_client_without_valid_credentials_is_refused(router, creds, session, variant):
    conf = role(creds, "worker")
    tls, auth = conf["transport"]["link"]["tls"], conf["transport"]["auth"]
    if variant == "nothing":  # trusts the CA, but brings no certificate and no password
        conf["transport"] = {"link": {"tls": {"root_ca_certificate_base64": tls["root_ca_certificate_base64"]}}}
    elif variant == "certificate_only":
        del conf["transport"]["auth"]
    elif variant == "password_only":
        for key in ("connect_certificate_base64", "connect_private_key_base64"):
            del tls[key]
        tls["enable_mtls"] = False
    elif variant == "wrong_password":
        auth["usrpwd"]["password"] = "not-the-password"
    elif variant == "wrong_user":
        auth["usrpwd"]["user"] = "admin"
    with pytest.raises(zenoh.ZError):
        session(router, conf)


@pytest.mark.integration
def test_plain_tcp_client_cannot_connect_to_the_tls_endpoint(router, session):
    tcp = router.replace("tls/localhost", "tcp/127.0.0.1")
    with pytest.raises(zenoh.ZError):
        session(tcp, {"connect": {"timeout_ms": 0, "exit_on_failure": True}})


@pytest.mark.integration
def test_worker_cannot_put_weights_rounds_or_allocations(router, creds, session):
    learner = session(router, role(creds, "learner"))
    optimiser = session(router, role(creds, "optimiser"))
    worker = session(router, role(creds, "worker"))
    other_worker = session(router, role(creds, "worker"))  # a session's own puts reach its own subscribers
    got = Inbox()
    subs = [learner.declare_subscriber(f"coaegis/{RUN}/worker/*/fragment", got),
            other_worker.declare_subscriber(f"coaegis/{RUN}/learner/weights", got),
            other_worker.declare_subscriber(f"coaegis/{RUN}/learner/round", got),
            optimiser.declare_subscriber(f"coaegis/{RUN}/learner/control", got)]
    # every subscription the check watches is routed (a permitted put reaches it) first
    routed(worker, f"coaegis/{RUN}/worker/w1/fragment", got)
    for key in ("weights", "round", "control"):
        routed(learner, f"coaegis/{RUN}/learner/{key}", got)
    forged = [f"coaegis/{RUN}/learner/weights", f"coaegis/{RUN}/learner/round", f"coaegis/{RUN}/learner/control",
              f"coaegis/{RUN}/optimiser/allocation"]
    for key in forged:
        worker.put(key, b"forged")
    # What a worker may do still works, and a learner's weights reach the workers:
    worker.put(f"coaegis/{RUN}/worker/w1/fragment", b"ok")
    learner.put(f"coaegis/{RUN}/learner/weights", b"real")
    wait_for(lambda: got.has(f"coaegis/{RUN}/worker/w1/fragment"), 10, "the worker's permitted fragment")
    wait_for(lambda: got.keys.count(f"coaegis/{RUN}/learner/weights") >= 1, 10, "the learner's weights")
    time.sleep(QUIET_S)
    assert got.keys.count(f"coaegis/{RUN}/learner/weights") == 1, got.keys  # only the learner's
    assert not got.has(f"coaegis/{RUN}/learner/round") and not got.has(f"coaegis/{RUN}/learner/control"), got.keys
    # Allocations: the monitor is the one that listens to everything.
    monitor = session(router, role(creds, "monitor"))
    seen = Inbox()
    subs.append(monitor.declare_subscriber("coaegis/**", seen))
    routed(optimiser, f"coaegis/{RUN}/optimiser/allocation", seen)  # the optimiser's own allocations reach it
    worker.put(f"coaegis/{RUN}/optimiser/allocation", b"forged")
    optimiser.put(f"coaegis/{RUN}/optimiser/distribution", b"real")
    wait_for(lambda: seen.has(f"coaegis/{RUN}/optimiser/distribution"), 10, "the optimiser's distribution")
    time.sleep(QUIET_S)
    assert not seen.has(f"coaegis/{RUN}/optimiser/allocation"), seen.keys
    for sub in subs:
        sub.undeclare()


@pytest.mark.integration
def test_worker_cannot_answer_the_optimisers_queries(router, creds, session):
    """The worker's queryable is declared first, the optimiser's legitimate one after it: once
    the learner's query is answered by the optimiser (the control), routes are up, and the
    worker's was never asked."""
    learner = session(router, role(creds, "learner"))
    worker = session(router, role(creds, "worker"))
    optimiser = session(router, role(creds, "optimiser"))
    answered = []
    key = f"coaegis/{RUN}/optimiser/rpc/allocation"
    q = worker.declare_queryable(key, lambda query: (answered.append(1), query.reply(query.key_expr, b"forged")))
    real = optimiser.declare_queryable(key, lambda query: query.reply(query.key_expr, b"real"))
    deadline = time.monotonic() + 10.0
    while True:
        replies = [r.ok.payload.to_bytes() for r in learner.get(key, timeout=2.0) if r.ok is not None]
        if replies or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert replies == [b"real"] and answered == []
    real.undeclare()
    q.undeclare()


@pytest.mark.integration
def test_queries_reach_only_the_queryables_a_role_may_ask(router, creds, session):
    """The learner's allocation query and the monitor's distribution and prunes queries are answered
    by the optimiser; the monitor's query of the optimiser's rpc keys never reaches it."""
    optimiser = session(router, role(creds, "optimiser"))
    learner = session(router, role(creds, "learner"))
    monitor = session(router, role(creds, "monitor"))
    asked = []

    def answer(query):
        asked.append(str(query.key_expr))
        query.reply(query.key_expr, b"answer")

    qs = [optimiser.declare_queryable(f"coaegis/{RUN}/optimiser/{k}", answer)
          for k in ("rpc/allocation", "rpc/finish", "distribution", "prunes")]
    time.sleep(0.5)

    def ok_replies(s, key):
        return [r.ok.payload.to_bytes() for r in s.get(key, timeout=3.0) if r.ok is not None]

    assert ok_replies(learner, f"coaegis/{RUN}/optimiser/rpc/allocation") == [b"answer"]
    assert ok_replies(monitor, f"coaegis/{RUN}/optimiser/distribution") == [b"answer"]
    assert ok_replies(monitor, f"coaegis/{RUN}/optimiser/prunes") == [b"answer"]
    assert ok_replies(learner, f"coaegis/{RUN}/optimiser/prunes") == []
    assert ok_replies(monitor, f"coaegis/{RUN}/optimiser/rpc/finish") == []
    assert f"coaegis/{RUN}/optimiser/rpc/finish" not in asked
    for q in qs:
        q.undeclare()


@pytest.mark.integration
def test_monitor_cannot_put_anything(router, creds, session):
    monitor = session(router, role(creds, "monitor"))
    observer = session(router, role(creds, "monitor"))
    learner = session(router, role(creds, "learner"))
    seen, learner_got = Inbox(), Inbox()
    subs = [observer.declare_subscriber("coaegis/**", seen),
            learner.declare_subscriber(f"coaegis/{RUN}/worker/*/fragment", learner_got)]
    routed(learner, f"coaegis/{RUN}/learner/metrics", seen)
    worker = session(router, role(creds, "worker"))
    routed(worker, f"coaegis/{RUN}/worker/w2/fragment", learner_got)
    with seen.lock:
        seen.keys.clear()  # (the worker's probes reached the observer too)
    forged = [f"coaegis/{RUN}/learner/weights", f"coaegis/{RUN}/learner/round", f"coaegis/{RUN}/learner/control",
              f"coaegis/{RUN}/learner/metrics", f"coaegis/{RUN}/optimiser/allocation",
              f"coaegis/{RUN}/optimiser/distribution", f"coaegis/{RUN}/optimiser/eval/request",
              f"coaegis/{RUN}/worker/w1/fragment", f"coaegis/{RUN}/worker/w1/episode", "coaegis/other/anything"]
    for key in forged:
        monitor.put(key, b"forged")
    learner.put(f"coaegis/{RUN}/learner/metrics", b"real")
    wait_for(lambda: seen.has(f"coaegis/{RUN}/learner/metrics"), 10, "the learner's metrics at the monitor")
    time.sleep(QUIET_S)
    assert seen.keys == [f"coaegis/{RUN}/learner/metrics"], seen.keys
    assert learner_got.keys == []
    # nor announce itself as a worker: a real worker's token, declared after the fake, is seen
    token = monitor.liveliness().declare_token(f"coaegis/{RUN}/live/worker/fake")
    real = worker.liveliness().declare_token(f"coaegis/{RUN}/live/worker/real")
    live_key = f"coaegis/{RUN}/live/worker/*"
    deadline = time.monotonic() + 10.0
    while True:
        live = sorted(str(r.ok.key_expr) for r in learner.liveliness().get(live_key, timeout=2.0) if r.ok)
        if live or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert live == [f"coaegis/{RUN}/live/worker/real"]
    real.undeclare()
    token.undeclare()
    for sub in subs:
        sub.undeclare()


@pytest.mark.integration
def test_short_run_through_the_secure_router(creds, tmp_path):
    """Optimiser, learner and two workers as processes, each with its role's config, in client mode
    through the TLS router on loopback. The workers start first and wait for the router."""
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    config = tmp_path / "config.toml"
    config.write_text('case = "smd"\n' + "".join(f"{k} = {v}\n" for k, v in SHORT.items()))
    run_dir = tmp_path / "run"
    procs = Procs(tmp_path / "logs")
    common = ["--run", "secure", "--config", str(config), "--connect", endpoint, "--zenoh-mode", "client"]
    try:
        for w in ("w0", "w1"):
            procs.start(f"worker-{w}", python() + ["coaegis.services.rollout_worker", *common, "--zenoh-config",
                                                   str(creds / "worker.json5"), "--worker-id", w])
        time.sleep(3.0)  # the workers are up, retrying against a router that is not there yet
        assert all(procs.procs[f"worker-{w}"].poll() is None for w in ("w0", "w1")), procs.logs()
        procs.start("router", python() + ["coaegis.services.cli", "router", "--config", str(ROUTER_CONFIG),
                                          "--certs", str(creds), "--listen", f"tls/127.0.0.1:{port}"])
        procs.start("optimiser", python() + ["coaegis.services.design_optimiser", *common, "--zenoh-config",
                                             str(creds / "optimiser.json5"), "--run-dir", str(run_dir)])
        procs.start("learner", python() + ["coaegis.services.learner", *common, "--zenoh-config", str(creds / "learner.json5"),
                                           "--run-dir", str(run_dir), "--min-workers", "2",
                                           "--startup-timeout", "60"])
        assert procs.wait("learner", 150) == 0, procs.logs()
        for name in ("optimiser", "worker-w0", "worker-w1"):
            assert procs.wait(name, 20) == 0, procs.logs()
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["total_steps"] == SHORT["total_steps"] and summary["workers"] == 2
        # Only benign rejections: a fragment answering a round re-sent after 5 s on a slow (loaded) machine.
        assert all(k.endswith("/duplicate") for k in summary["rejected_messages"]), summary["rejected_messages"]
        print(f"secure run: {summary['steps_per_s']:.0f} steps/s over TLS through the router", file=sys.stderr)
    finally:
        procs.stop_all()


@pytest.mark.integration
def test_router_runs_until_sigterm(tmp_path):
    """`coaegis router` (open profile here) serves until SIGTERM, then exits 0; a bad --certs
    directory is an error before anything listens."""
    import signal

    port = free_port()
    procs = Procs(tmp_path / "logs")
    try:
        router = procs.start("router", python() + ["coaegis.services.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"])
        wait_for(lambda: port_open("127.0.0.1", port), 30, "the router")
        s = zenoh.open(zenoh_config([f"tcp/127.0.0.1:{port}"], None, "client"))
        try:
            assert len(s.info.routers_zid()) == 1
        finally:
            s.close()
        time.sleep(1.0)
        assert router.poll() is None
        os.killpg(router.pid, signal.SIGTERM)
        assert router.wait(timeout=15) == 0, procs.logs()
        bad = procs.start("bad", python() + ["coaegis.services.cli", "router", "--config", str(ROUTER_CONFIG),
                                             "--certs", str(tmp_path / "nowhere")])
        assert bad.wait(timeout=30) == 1
        assert "coaegis certs" in procs.log("bad")
    finally:
        procs.stop_all()
