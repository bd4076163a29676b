"""One import name: everything installed lives under `coaegis.`, nothing under two names.

The wheel is built from the checkout and its file list inspected against the tree, so a new
subpackage cannot be left out of the wheel. The editable install is one static path entry,
`src/`, where `coaegis/common` and `coaegis/services` link to the layout's top-level folders:
static tools read it, and nothing but `coaegis` becomes importable.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def sysconfig_purelib() -> str:
    return sysconfig.get_paths()["purelib"]


def test_the_halves_are_links_to_the_top_level_folders():
    for half in ("common", "services"):
        link = REPO / "src" / "coaegis" / half
        assert link.is_symlink() and link.resolve() == (REPO / half).resolve(), link


@pytest.mark.integration
def test_only_coaegis_is_importable_from_the_install():
    code = ("import importlib, coaegis, coaegis.common, coaegis.services.cli\n"
            "for name in ('common', 'services', 'tests', 'benchmarks', 'studies', 'coaegis.coaegis',\n"
            "             'coaegis.studies', 'coaegis.benchmarks', 'coaegis.tests'):\n"
            "    try:\n"
            "        importlib.import_module(name)\n"
            "        print('importable', name)\n"
            "    except ImportError:\n"
            "        pass\n"
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], cwd="/", capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["ok"]


def test_the_install_declares_one_static_path_and_no_import_hook():
    site = Path(sysconfig_purelib())
    pth = [p for p in site.glob("*.pth") if "coaegis" in p.name]
    if not any(p.name.startswith("__editable__") for p in pth):
        pytest.skip("coaegis is not installed in editable mode here")
    entries = [line.strip() for p in pth for line in p.read_text().splitlines() if line.strip()]
    assert entries == [str((REPO / "src").resolve())]  # a path, not an `import` line
    assert not list(site.glob("__editable__*coaegis*finder.py"))


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_the_wheel_holds_coaegis_only_with_its_data_files(tmp_path):
    src = tmp_path / "src"  # (setuptools builds in the source tree: a copy keeps the checkout clean)
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "__pycache__",
                                                             "runs", ".pytest_cache"))
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                          str(tmp_path), str(src)], capture_output=True, text=True, timeout=220)
    assert out.returncode == 0, out.stderr[-3000:]
    wheel, = tmp_path.glob("coaegis-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert tops == {"coaegis"}  # no top-level `common` or `services` to collide with other projects
    tree = {"coaegis/" + str(p.relative_to(REPO)) for top in ("common", "services")
            for p in (REPO / top).rglob("*.py") if "__pycache__" not in p.parts}
    assert tree <= set(names), sorted(tree - set(names))[:5]
    for needed in ("coaegis/__init__.py", "coaegis/common/cases/glider/kernel.py", "coaegis/services/cli.py",
                   "coaegis/services/router/secure_profile.json5", "coaegis/services/monitor/static/index.html"):
        assert needed in names, needed
    entry = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "coaegis = coaegis.services.cli:main" in entry


@pytest.mark.integration
def test_the_halves_refuse_a_second_name():
    for name in ("common", "services"):
        out = subprocess.run([sys.executable, "-c", f"import {name}"], cwd=REPO, capture_output=True, text=True,
                             timeout=60)
        assert out.returncode == 1 and f"import coaegis.{name}, not {name}" in out.stderr, out.stderr[-2000:]


@pytest.mark.integration
def test_import_coaegis_registers_the_envs_without_torch():
    code = ("import sys, gymnasium as gym, coaegis\n"
            "env = gym.make('coaegis/SpringMassDamper-v0')\n"
            "obs, _ = env.reset(seed=0, options={'design': {'k': 0.5, 'c': -0.2}})\n"
            "print(obs.shape, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd="/", capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["(4,)", "False"]
