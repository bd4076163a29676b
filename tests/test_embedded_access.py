"""The embedded run is closed by default: per-run credentials, a loopback router with the secure
profile's rules, services as clients (nothing but the hub listens), and no fallback to an open
hub when a credential file is missing, corrupted or readable by others.

Zenoh does not tell Python that a peer failed to authenticate, so the strangers are tested by
observation: sessions that subscribe to everything and send a stop, a rival learner token and
junk see nothing and change nothing, while a session with the monitor's credentials (the
positive control) sees the run and one with the worker's gets its junk counted.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from coaegis.common import messages
from runs import SHORT, coaegis
from coaegis.services.bus import zenoh_config
from coaegis.services.keys import Keys
from coaegis.services.router import embedded

pytestmark = pytest.mark.integration

OBSERVE_S = 5.0  # how long a stranger gets to see (and not see) the run
FORGED = "f0rged00"  # the strangers' learner incarnation
STOP = messages.encode("control", {"command": "stop", "reason": "a stranger says so"})
JUNK = msgpack.packb({"schema": "nonsense", "v": messages.SCHEMA_VERSION})


class Seen:
    """Keys a session received, thread-safe, except what the strangers sent each other (the
    default-config strangers find each other by scouting)."""

    def __init__(self, theirs: tuple[bytes, ...] = ()):
        self.keys: list[str] = []
        self.theirs = theirs
        self.lock = threading.Lock()

    def __call__(self, sample):
        key = str(sample.key_expr)
        if sample.payload.to_bytes() in self.theirs or key.endswith(f"/{FORGED}"):
            return
        with self.lock:
            self.keys.append(key)

    def all(self) -> list[str]:
        with self.lock:
            return list(self.keys)


def _listening_sockets(pid: int) -> list[str]:
    """'tcp 127.0.0.1:PORT' for each TCP socket of `pid` in LISTEN, 'udp ADDR:PORT' for each bound UDP one."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/net/{proto}").read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if inode in inodes and (proto.startswith("udp") or state == "0A"):
                addr, port = local.split(":")
                host = ".".join(str(int(addr[i:i + 2], 16)) for i in (6, 4, 2, 0)) if len(addr) == 8 else addr
                out.append(f"{proto[:3]} {host}:{int(port, 16)}")
    return out


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _stranger_configs(run_dir: Path, hub: str) -> dict[str, zenoh.Config]:
    port = hub.rsplit(":", 1)[1]
    ca = (run_dir / "credentials" / "ca.crt").read_text()
    plain = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])  # plain TCP to the TLS port
    tls_no_cert = zenoh_config(connect=[f"tls/127.0.0.1:{port}"])  # trusts the run's CA, brings no certificate
    tls_no_cert.insert_json5("transport/link/tls/root_ca_certificate_base64",
                             json.dumps(__import__("base64").b64encode(ca.encode()).decode()))
    scouting = zenoh.Config()  # Zenoh's defaults: multicast scouting and a listener of its own
    return {"plain_tcp": plain, "tls_without_certificate": tls_no_cert, "scouting": scouting}


def test_a_stranger_sees_nothing_and_changes_nothing_and_only_the_hub_listens(tmp_path):
    run_dir = tmp_path / "closed"
    total = 196608  # long enough (about 15 s) that the run outlives the observation window on a fast machine
    proc = subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "run", "smd", "--workers", "2", "--seed", "0",
                             "--run-dir", str(run_dir), "--no-progress", *SHORT, "--total-steps", str(total)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sessions = []
    try:
        deadline = time.monotonic() + 60
        while not (run_dir / "hub.txt").exists() or not (run_dir / "run.json").exists():
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        hub = (run_dir / "hub.txt").read_text().strip()
        assert re.fullmatch(r"tls/127\.0\.0\.1:\d+", hub), hub
        keys = Keys(json.loads((run_dir / "run.json").read_text())["run"])
        creds = run_dir / "credentials"
        assert stat.S_IMODE(creds.stat().st_mode) == 0o700
        assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in creds.iterdir())
        assert sorted(p.name for p in creds.iterdir()) == sorted(embedded.KEPT)  # no CA key left behind

        # the strangers: each subscribes to everything, data and liveliness, in one session ...
        strangers = {}
        for name, conf in _stranger_configs(run_dir, hub).items():
            s = zenoh.open(conf)
            sessions.append(s)
            seen = Seen(theirs=(STOP, JUNK))
            s.declare_subscriber("coaegis/**", seen)
            s.liveliness().declare_subscriber("coaegis/**", seen, history=True)
            strangers[name] = seen
        # ... and sends, from another, a stop, a rival learner token, a forged fragment and a query
        forgers = []
        for name, conf in _stranger_configs(run_dir, hub).items():
            s = zenoh.open(conf)
            sessions.append(s)
            s.liveliness().declare_token(keys.live_learner(FORGED))
            forgers.append(s)
        # the positive controls: the monitor's credentials see the run, the worker's junk is counted
        monitor = zenoh.open(zenoh_config([hub], mode="client", base_file=str(creds / "monitor.json5")))
        insider = zenoh.open(zenoh_config([hub], mode="client", base_file=str(creds / "worker.json5")))
        sessions += [monitor, insider]
        control = Seen()
        monitor.declare_subscriber("coaegis/**", control)

        deadline = time.monotonic() + 90
        while not any(k.endswith("/learner/metrics") for k in control.all()):  # the run is under way
            assert time.monotonic() < deadline and proc.poll() is None, control.all()[:5]
            time.sleep(0.05)
        # nothing listens but the hub: the services are clients. Looked at while the learner surely
        # runs (it just published); once training ends, the learner and the workers exit.
        port = int(hub.rsplit(":", 1)[1])
        assert _listening_sockets(proc.pid) == [f"tcp 127.0.0.1:{port}"]
        children = _children(proc.pid)
        assert len(children) == 4  # the optimiser, the learner and two workers
        for child in children:
            assert _listening_sockets(child) == [], child

        opened = time.monotonic()
        replies = []
        while time.monotonic() - opened < OBSERVE_S:
            for s in forgers:
                s.put(keys.control, STOP)
                s.put(keys.fragment("stranger"), JUNK)
                replies += [r for r in s.get("coaegis/**", timeout=0.2) if r.ok is not None]
            insider.put(keys.fragment("insider"), b"\xc1")  # never valid msgpack
            time.sleep(0.2)
        assert proc.poll() is None, "the run ended inside the observation window: make it longer"
        during = control.all()
        assert sum(k.endswith("/learner/weights") for k in during) >= 2, during[-5:]  # the run went on
        for name, seen in strangers.items():
            assert seen.all() == [], (name, seen.all()[:5])
        assert replies == []

        _, err = proc.communicate(timeout=180)
    finally:
        for s in reversed(sessions):
            s.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["total_steps"] == total  # no stop, no rival token got in
    assert set(summary["rejected_messages"]) == {"fragment/not_msgpack"}, summary["rejected_messages"]
    assert summary["rejected_messages"]["fragment/not_msgpack"] >= 1  # the insider's junk: counted
    assert json.loads((run_dir / "optimiser-rejections.json").read_text()) == {}
    logs = "".join(p.read_text() for p in (run_dir / "logs").glob("worker-*.log"))
    assert "rejected messages: none" in logs and "message (" not in logs and "a stranger says so" not in logs


@pytest.fixture(scope="module")
def unfinished_run(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("unfinished") / "run"
    result = coaegis("run", "smd", "--run-dir", str(d), "--no-progress", "--workers", "1", *SHORT,
                     "--total-steps", "2048")
    assert result.returncode == 0, result.stderr[-3000:]
    (d / "summary.json").unlink()  # resumable again
    return d


@pytest.fixture
def run_dir(unfinished_run, tmp_path) -> Path:
    """A run directory that `coaegis run --resume` would continue: config, run id, hub, credentials."""
    return Path(shutil.copytree(unfinished_run, tmp_path / "run"))  # (copy2: modes kept)


def _refusals(run_dir: Path) -> list[subprocess.CompletedProcess]:
    """The three ways in: resume the run, join a worker, watch it."""
    return [coaegis("run", "--resume", str(run_dir), "--no-progress", timeout=60),
            coaegis("worker", "--run-dir", str(run_dir), "--connect-timeout", "1", timeout=60),
            coaegis("monitor", "--run-dir", str(run_dir), "--port", "0", timeout=60)]


def test_readable_credentials_are_refused_with_the_command_that_fixes_them(run_dir):
    creds = run_dir / "credentials"
    os.chmod(creds / "worker.json5", 0o640)
    os.chmod(creds / "monitor.json5", 0o644)
    hub_before = (run_dir / "hub.txt").read_text()
    for result in _refusals(run_dir):
        assert result.returncode in (1, 2), result.stderr[-2000:]
        assert "readable by group or others" in result.stderr and f"chmod -R go-rwx {creds}" in result.stderr, \
            result.stderr[-2000:]
    loadgen = coaegis("loadgen", "--run-dir", str(run_dir), "--count", "1", timeout=60)
    assert loadgen.returncode == 2 and f"chmod -R go-rwx {creds}" in loadgen.stderr, loadgen.stderr[-2000:]
    assert (run_dir / "hub.txt").read_text() == hub_before  # refused before any hub was opened
    assert not (run_dir / "summary.json").exists()
    subprocess.run(["chmod", "-R", "go-rwx", str(creds)], check=True)  # the fix it names works
    assert embedded.check(run_dir) == creds


@pytest.mark.parametrize("damage", ["missing", "corrupted"])
def test_a_missing_or_corrupted_credential_file_is_named_and_never_an_open_hub(run_dir, damage):
    creds = run_dir / "credentials"
    for name in ("monitor.json5", "worker.json5", "router.key"):
        path = creds / name
        if damage == "missing":
            path.unlink()
        else:
            path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    hub_before = (run_dir / "hub.txt").read_text()
    logs_before = {p.name: p.stat().st_size for p in (run_dir / "logs").iterdir()}
    results = _refusals(run_dir)
    word = "missing credential file" if damage == "missing" else "corrupted credential file"
    for result, name in zip(results, ("router.key", "worker.json5", "monitor.json5")):
        assert result.returncode in (1, 2), result.stderr[-2000:]
        assert word in result.stderr and str(creds / name) in result.stderr, (name, result.stderr[-2000:])
    assert (run_dir / "hub.txt").read_text() == hub_before
    assert {p.name: p.stat().st_size for p in (run_dir / "logs").iterdir()} == logs_before  # nothing started


@pytest.mark.parametrize("damage", ["ca.crt", "passwords.txt", "password_mismatch", "not_base64"])
def test_check_names_each_damaged_file(tmp_path, damage):
    creds = embedded.create(tmp_path)
    assert embedded.check(tmp_path) == creds
    if damage == "ca.crt":
        (creds / "ca.crt").write_text("-----BEGIN CERTIFICATE-----\nnonsense\n-----END CERTIFICATE-----\n")
        expected = f"corrupted credential file {creds / 'ca.crt'}"
    elif damage == "passwords.txt":
        (creds / "passwords.txt").write_text("learner:x\nworker\n")
        expected = f"corrupted credential file {creds / 'passwords.txt'}"
    elif damage == "password_mismatch":
        lines = (creds / "passwords.txt").read_text().splitlines()
        (creds / "passwords.txt").write_text("\n".join(["learner:other", *lines[1:]]) + "\n")
        expected = f"credential file {creds / 'learner.json5'} does not match"
    else:
        path = creds / "optimiser.json5"
        path.write_text(path.read_text().replace('"connect_private_key_base64": "', '"connect_private_key_base64": "!'))
        expected = f"corrupted credential file {creds / 'optimiser.json5'}"
    with pytest.raises(embedded.AccessError, match=re.escape(expected)):
        embedded.check(tmp_path)


def test_a_new_run_replaces_credentials_and_a_resume_keeps_them(run_dir):
    before = (run_dir / "credentials" / "passwords.txt").read_text()
    assert embedded.ensure(run_dir, resume=True) == run_dir / "credentials"
    assert (run_dir / "credentials" / "passwords.txt").read_text() == before
    embedded.ensure(run_dir, resume=False)
    assert (run_dir / "credentials" / "passwords.txt").read_text() != before


def test_insecure_runs_an_open_hub_with_a_warning(tmp_path):
    result = coaegis("run", "smd", "--insecure", "--run-dir", str(tmp_path / "open"), "--no-progress",
                     "--workers", "1", *SHORT, "--total-steps", "2048")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "warning: --insecure" in result.stderr and "any process on this machine can join" in result.stderr
    assert (tmp_path / "open" / "hub.txt").read_text().startswith("tcp/127.0.0.1:")
    assert not (tmp_path / "open" / "credentials").exists()
