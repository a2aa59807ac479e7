"""The package as users get it: a wheel installed outside the checkout, the library without the live extra.

The wheel test installs the wheel with ``--no-deps`` into a fresh venv and lets that venv see this
environment's third-party packages through a ``.pth`` line (``.pth`` files of that folder, such as the
editable install's finder, are not processed that way), so ``ferl`` and ``ferl_services`` come from the
wheel only, and nothing of the checkout is importable.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _package_dirs() -> set[str]:
    """Import names of every package folder of the checkout, as the wheel installs them."""
    names = set()
    for top, installed in (("ferl", "ferl"), ("services", "ferl_services")):
        for init in (REPO / top).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / top).parts
            names.add(".".join((installed, *rel)))
    return names | {"ferl_services.schemas"}


def test_every_package_folder_of_the_checkout_is_in_the_wheel_list():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    assert listed == _package_dirs()


@pytest.mark.slow
def test_the_method_imports_without_zenoh_rerun_or_matplotlib():
    code = ("import sys; sys.modules.update(zenoh=None, rerun=None, matplotlib=None)\n"
            "import ferl.features, ferl.reward, ferl.planning, ferl.capture, ferl.teach, ferl.sim, ferl.io\n"
            "import ferl.cli.main as m; p = m.build_parser(); print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


@pytest.mark.slow
def test_a_wheel_installed_outside_the_checkout_runs_a_live_session(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # nothing of a checkout on the path
    wheels = tmp_path / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "-q", "-w", str(wheels)],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    (wheel,) = wheels.glob("ferl-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120, env=env)
    py = venv / "bin" / "python"
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True, env=env).stdout.strip()
    (Path(site) / "_ferl_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    work = tmp_path / "elsewhere"
    work.mkdir()

    def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run([*args], capture_output=True, text=True, timeout=timeout, cwd=work, env=env)

    where = run(str(py), "-c", "import ferl, ferl_services.common.codec as c; print(ferl.__file__, c.SCHEMA_DIR)")
    assert where.returncode == 0, where.stderr
    assert str(REPO) not in where.stdout and where.stdout.count(site) == 2
    generic = run(str(py), "-c", "import services")
    assert generic.returncode == 1 and "No module named 'services'" in generic.stderr
    helps = run(str(venv / "bin" / "ferl"), "--help")
    assert helps.returncode == 0 and " up " in helps.stdout and " serve " in helps.stdout
    up = run(str(venv / "bin" / "ferl"), "up", "--feature", "table", "--n-traces", "2", "--epochs", "5",
             "--rerun", "off", "--recordings", "rec", "--session", "wheel1", timeout=400)
    assert up.returncode == 0, up.stderr[-3000:]
    assert "Learned in session wheel1" in up.stdout
    assert len(list((work / "rec" / "wheel1" / "traces").glob("*.npz"))) == 2
