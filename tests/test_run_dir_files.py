"""The files of a run directory other than checkpoints are read as data, with an error naming the
file on malformed content: run.json, hub.txt, distribution.jsonl (resumed), and the env module
a config names is imported neither from the run nor from the current directory."""

from __future__ import annotations

import sys

import pytest

from coaegis.common.cases import env_import
from coaegis.common.distribution_log import LogError
from coaegis.common.run_json import RunJsonError, read_run_id
from coaegis.services.design_optimiser.service import lines_up_to
from coaegis.services.monitor.service import MonitorError, read_hub


@pytest.mark.parametrize("text, says", [
    (None, "cannot read it"), ("", "not JSON"), ("garbage", "not JSON"), ("[1]", 'expected {"run": RUN_ID}'),
    ('{"run": 5}', 'expected {"run": RUN_ID}'), ('{"id": "x"}', 'expected {"run": RUN_ID}'),
    ('{"run": "a/b"}', "run id 'a/b'"), (b"\xff\xfe", "not JSON"),
])
def test_a_malformed_run_json_is_named(tmp_path, text, says):
    if text is not None:
        (tmp_path / "run.json").write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(RunJsonError, match=rf"{tmp_path / 'run.json'}: .*{says.replace('{', '.').replace('}', '.')}"):
        read_run_id(tmp_path)


def test_a_run_json_gives_its_run_id(tmp_path):
    (tmp_path / "run.json").write_text('{"run": "smd-gmm-s0-1"}\n')
    assert read_run_id(tmp_path) == "smd-gmm-s0-1"


def test_the_monitor_names_a_malformed_hub_txt(tmp_path):
    assert read_hub(tmp_path) is None  # not written yet: the monitor waits
    (tmp_path / "hub.txt").write_text("tls/127.0.0.1:7447\n")
    assert read_hub(tmp_path) == "tls/127.0.0.1:7447"
    for bad in ("", "http://evil", "tcp/127.0.0.1:7447 --flag", "\x00\x01"):
        (tmp_path / "hub.txt").write_text(bad)
        with pytest.raises(MonitorError, match=rf"corrupted {tmp_path / 'hub.txt'}"):
            read_hub(tmp_path)


def test_a_resumed_distribution_log_keeps_a_cut_last_line_out_and_names_a_bad_one(tmp_path):
    path = tmp_path / "distribution.jsonl"
    path.write_text('{"version": 0}\n{"version": 3}\n{"version": 5}\n{"vers')
    assert lines_up_to(path, 3) == ['{"version": 0}\n', '{"version": 3}\n']
    for bad in ("not json", "[1, 2]", '{"version": "3"}'):
        path.write_text('{"version": 0}\n' + bad + '\n{"version": 5}\n')
        with pytest.raises(LogError, match=rf"{path}:2: malformed line"):
            lines_up_to(path, 3)


TRAP = "import pathlib\npathlib.Path({marker!r}).write_text(__file__)\nWHERE = 'trap'\n"


def test_the_env_module_is_not_imported_from_the_run_or_the_current_directory(tmp_path, monkeypatch, capsys):
    name = "coaegis_test_trust_env"
    run_dir, cwd, installed = tmp_path / "run", tmp_path / "cwd", tmp_path / "site"
    for d in (run_dir, cwd, installed):
        d.mkdir()
    markers = [tmp_path / "from-run", tmp_path / "from-cwd"]
    (run_dir / f"{name}.py").write_text(TRAP.format(marker=str(markers[0])))
    (cwd / f"{name}.py").write_text(TRAP.format(marker=str(markers[1])))
    (installed / f"{name}.py").write_text("WHERE = 'installed'\n")
    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "path", ["", str(cwd), ".", str(run_dir), *sys.path, str(installed)])
    monkeypatch.setattr(env_import, "_source", dict(env_import._source))
    monkeypatch.delitem(sys.modules, name, raising=False)
    before = list(sys.path)
    env_import.named_by(run_dir / "config.toml")
    try:
        env_import.import_env_module(name)
        assert sys.modules[name].WHERE == "installed"
    finally:
        sys.modules.pop(name, None)
    assert not [m for m in markers if m.exists()]
    assert sys.path == before
    assert f"importing the env module '{name}' named by {run_dir / 'config.toml'}" in capsys.readouterr().err


def test_an_env_module_already_imported_from_the_current_directory_is_refused(tmp_path, monkeypatch):
    name = "coaegis_test_trust_env2"
    (tmp_path / f"{name}.py").write_text("WHERE = 'cwd'\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [str(tmp_path), *sys.path])
    monkeypatch.setattr(env_import, "_source", dict(env_import._source))
    __import__(name)
    try:
        with pytest.raises(ImportError, match="already imported from"):
            env_import.import_env_module(name)
    finally:
        sys.modules.pop(name, None)
