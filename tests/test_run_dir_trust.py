"""A run directory is data: `coaegis evaluate RUN` and `coaegis run --resume RUN` run no code from
it. Pickled, cut, flipped and foreign-format checkpoints are refused by name; pickled ones of an
older coaegis become readable through `coaegis convert-checkpoints` only; the env module a run's
config names is imported neither from the run directory nor from the current one."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from coaegis.common import checkpoint
from runs import coaegis
from test_local_run import kill_launcher_then_resume, strip_volatile

pytestmark = pytest.mark.integration

TESTS = Path(__file__).resolve().parent


class Trap:
    """Unpickled, it creates the marker file."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def copy_run(short_run, tmp_path: Path, finished: bool) -> Path:
    run_dir = tmp_path / "run"
    shutil.copytree(short_run[0], run_dir)
    if not finished:
        (run_dir / "summary.json").unlink()
    return run_dir


def evaluate(run_dir: Path, **kwargs):
    return coaegis("evaluate", str(run_dir), "--episodes", "2", **kwargs)


def resume(run_dir: Path):
    return coaegis("run", "--resume", str(run_dir), "--workers", "2", "--no-progress")


def as_pickles(run_dir: Path) -> None:
    """Every checkpoint as an older coaegis wrote it: the state pickled, numpy arrays and all."""
    for path in checkpoint.run_checkpoints(run_dir):
        torch.save(checkpoint.load(path, checkpoint.kind_of(path)), path)


def test_the_services_refuse_a_pickle_payload_and_exit_3(short_run, tmp_path):
    """Started by hand on the run directory (as in a cluster), each service refuses before it
    trains: exit 3 (a launcher does not restart it), the file named, the payload never run."""
    marker = tmp_path / "pwned"
    run_dir = copy_run(short_run, tmp_path, False)
    for service, name in (("learner", "learner.pt"), ("optimiser", "optimiser.pt")):
        path = run_dir / "checkpoints" / name
        torch.save({"state": Trap(marker)}, path)
        result = coaegis(service, "--run", "r1", "--config", str(run_dir / "config.toml"), "--run-dir", str(run_dir),
                         "--resume", "--zenoh-mode", "peer", "--listen", "tcp/127.0.0.1:0", timeout=120)
        assert result.returncode == 3, result.stderr[-2000:]
        assert f"cannot resume: refusing {path}: it holds Python objects, not data" in result.stderr
        assert not marker.exists()


@pytest.mark.parametrize("name", ["learner.pt", "optimiser.pt"])
def test_a_pickle_payload_is_refused_by_evaluate_and_resume_and_never_runs(short_run, tmp_path, name):
    marker = tmp_path / "pwned"
    for finished, command in ((True, evaluate), (False, resume)):
        run_dir = copy_run(short_run, tmp_path / command.__name__, finished)
        path = run_dir / "checkpoints" / name
        torch.save({"format": checkpoint.format_name(checkpoint.kind_of(path)), "state": Trap(marker)}, path)
        if name == "optimiser.pt" and command is evaluate:
            path = run_dir / "checkpoints" / "learner.pt"  # evaluate reads the learner's only
            torch.save({"ppo": Trap(marker)}, path)
        log = (run_dir / "logs" / "learner.log").read_text()
        result = command(run_dir)
        assert result.returncode != 0, result.stdout
        assert f"refusing {path}: it holds Python objects, not data (torch.load weights_only=True:" in result.stderr
        assert not marker.exists()
        assert (run_dir / "logs" / "learner.log").read_text() == log  # no learner was started


def test_cut_flipped_and_foreign_checkpoints_are_refused_by_name(short_run, tmp_path):
    for i, (name, spoil, says) in enumerate([
        ("learner.pt", lambda raw: raw[: len(raw) // 2], "truncated or corrupted checkpoint"),
        ("optimiser.pt", lambda raw: raw[:-20], "truncated or corrupted checkpoint"),
        ("learner.pt", lambda raw: raw[:400] + bytes([raw[400] ^ 4]) + raw[401:], "corrupted checkpoint"),
        ("optimiser.pt", lambda raw: raw[:-700] + bytes([raw[-700] ^ 1]) + raw[-699:], "corrupted checkpoint"),
    ]):
        for finished, command in ((True, evaluate), (False, resume)):
            if command is evaluate and name != "learner.pt":
                continue
            run_dir = copy_run(short_run, tmp_path / f"{i}-{command.__name__}", finished)
            path = run_dir / "checkpoints" / name
            path.write_bytes(spoil(path.read_bytes()))
            result = command(run_dir)
            assert result.returncode != 0 and f"{path}: " in result.stderr and says in result.stderr, result.stderr
    run_dir = copy_run(short_run, tmp_path / "foreign", False)
    path = run_dir / "checkpoints" / "optimiser.pt"
    state = checkpoint.encode(checkpoint.load(path, "optimiser"))
    torch.save({"format": "coaegis.optimiser/9", "sha256": checkpoint.digest(state), "state": state}, path)
    result = resume(run_dir)
    assert result.returncode != 0
    assert (f"{path}: checkpoint format 'coaegis.optimiser/9' is not one this coaegis reads (coaegis.optimiser/1)"
            in result.stderr)


def test_an_old_run_evaluates_after_convert_checkpoints_and_not_before(short_run, tmp_path):
    run_dir = copy_run(short_run, tmp_path, True)
    reference = evaluate(run_dir)
    assert reference.returncode == 0, reference.stderr
    as_pickles(run_dir)
    refused = evaluate(run_dir)
    assert refused.returncode != 0 and f"`coaegis convert-checkpoints {run_dir}`" in refused.stderr
    asked = coaegis("convert-checkpoints", str(run_dir), stdin=subprocess.DEVNULL)
    assert asked.returncode != 0 and "unpickles" in asked.stderr and "--yes" in asked.stderr
    assert not list((run_dir / "checkpoints").glob("*.pickle.bak"))
    converted = coaegis("convert-checkpoints", str(run_dir), "--yes")
    assert converted.returncode == 0, converted.stderr
    assert "only run directories you trust" in converted.stderr
    paths = checkpoint.run_checkpoints(run_dir)
    assert paths and all((p.with_name(p.name + ".pickle.bak")).exists() for p in paths)
    assert converted.stdout.count("converted to coaegis.") == len(paths)
    after = evaluate(run_dir)
    assert after.returncode == 0, after.stderr
    assert after.stdout == reference.stdout  # the very same policy: the same numbers
    again = coaegis("convert-checkpoints", str(run_dir), "--yes")
    assert again.returncode == 0 and again.stdout.count("left as it is") == len(paths)


def test_an_old_interrupted_run_resumes_after_convert_checkpoints_with_the_uninterrupted_result(short_run, tmp_path):
    _, reference = short_run

    def old_then_converted(run_dir: Path) -> None:
        as_pickles(run_dir)
        refused = resume(run_dir)
        assert refused.returncode != 0 and f"`coaegis convert-checkpoints {run_dir}`" in refused.stderr
        assert not (run_dir / "summary.json").exists()
        converted = coaegis("convert-checkpoints", str(run_dir), "--yes")
        assert converted.returncode == 0, converted.stderr

    resumed = kill_launcher_then_resume(tmp_path / "resumed", before_resume=old_then_converted)
    assert strip_volatile(resumed) == strip_volatile(reference)


TRAP_MODULE = """import pathlib
pathlib.Path({marker!r}).write_text("imported from " + __file__)
raise SystemExit("the trap module was imported")
"""


def test_the_env_module_is_not_imported_from_the_run_or_the_current_directory(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    run_dir = tmp_path / "run"
    out = subprocess.run([sys.executable, "-m", "coaegis.services.cli", "run", "--env", "design_envs:Spring-v0",
                          "--design-space", "k=0.5:4", "--workers", "1", "--run-dir", str(run_dir), "--no-progress",
                          "--total-steps", "512", "--set", "algorithm.n_env=4", "--set", "algorithm.n_step=64",
                          "--set", "algorithm.n_inner=1", "--set", "algorithm.n_freeze=1",
                          "--set", "algorithm.n_design=2", "--set", "evaluation.n_eval=2"],
                         capture_output=True, text=True, timeout=240, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    markers = [tmp_path / "from-run-dir", tmp_path / "from-cwd"]
    for where, marker in zip((run_dir, cwd), markers):
        (where / "design_envs.py").write_text(TRAP_MODULE.format(marker=str(marker)))
    result = subprocess.run([sys.executable, "-m", "coaegis.services.cli", "evaluate", str(run_dir), "--episodes", "2"],
                            capture_output=True, text=True, timeout=240, env=env, cwd=cwd)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"importing the env module 'design_envs' named by {run_dir / 'config.toml'}" in result.stderr
    assert not [m for m in markers if m.exists()]
    # the run's own directory as the current one: still the installed module
    result = subprocess.run([sys.executable, "-m", "coaegis.services.cli", "evaluate", ".", "--episodes", "2"],
                            capture_output=True, text=True, timeout=240, env=env, cwd=run_dir)
    assert result.returncode == 0, result.stderr[-3000:]
    assert not [m for m in markers if m.exists()]


def test_resume_and_evaluate_name_a_malformed_config_toml_or_run_json(short_run, tmp_path):
    for i, (name, text) in enumerate([("config.toml", "seed = ["), ("config.toml", 'seed = "a"'),
                                      ("run.json", "[1]"), ("run.json", '{"run": "../x"}')]):
        run_dir = copy_run(short_run, tmp_path / str(i), False)
        (run_dir / name).write_text(text)
        result = resume(run_dir)
        assert result.returncode == 2 and f"{run_dir / name}: " in result.stderr, result.stderr
        if name == "config.toml":
            (run_dir / "summary.json").write_text((short_run[0] / "summary.json").read_text())
            result = evaluate(run_dir)
            assert result.returncode != 0 and f"{run_dir / name}: " in result.stderr, result.stderr
