"""The plain install carries no camera stack: depthai is the ``oakd`` extra. Without it, a
configuration that names the OAK-D still checks and runs: one log line says what is missing and
how to install it, and the daemon runs without a camera (mode no_camera), never a traceback.

depthai is hidden from a child interpreter (``sys.modules["depthai"] = None``, which makes both
its import and its look-up fail, as on a machine without it), so these tests run the same
whether or not this machine has it.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import skynav
from skynav.drivers.camera.oak import MISSING_DEPTHAI

ROOT = Path(__file__).resolve().parents[1]

WITHOUT_DEPTHAI = (
    "import sys\n"
    "sys.modules['depthai'] = None\n"
    "sys.argv = ['skynav', *sys.argv[1:]]\n"
    "from skynav.cli import console_main\n"
    "console_main()\n"
)


def run_without_depthai(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", WITHOUT_DEPTHAI, *args], capture_output=True,
                          text=True, timeout=300)


def oak_config(tmp_path: Path) -> Path:
    cfg = tmp_path / "c.toml"
    (tmp_path / "state").mkdir()
    cfg.write_text(
        f'[vehicle]\nstate_dir = "{tmp_path / "state"}"\n'
        f'[skylight]\nport = "{tmp_path / "ttyUSB9"}"\n'  # unplugged: retried, not an error
        '[camera]\nsource = "depthai"\n[mavlink]\nenabled = false\n[zenoh]\nenabled = false\n'
    )
    return cfg


def test_depthai_is_an_extra_and_the_test_extra_brings_it() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not any(d.lower().startswith("depthai") for d in project["dependencies"])
    extras = project["optional-dependencies"]
    assert any(d.startswith("depthai") for d in extras["oakd"])
    assert "skynav[oakd]" in extras["test"]


def test_config_check_without_depthai_warns_in_one_line(tmp_path: Path) -> None:
    res = run_without_depthai("config", "check", str(oak_config(tmp_path)))
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if "depthai" in ln]
    assert len(lines) == 1 and MISSING_DEPTHAI in lines[0] and "skynav[oakd]" in lines[0]


def test_run_without_depthai_runs_without_a_camera(tmp_path: Path) -> None:
    res = run_without_depthai("--log-level", "info", "run", "--config", str(oak_config(tmp_path)),
                              "--duration", "2")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    errors = [ln for ln in res.stderr.splitlines() if " ERROR " in f" {ln} "]
    assert len(errors) == 1 and MISSING_DEPTHAI in errors[0], res.stderr[-3000:]
    assert "running without a camera" in errors[0]


def test_the_version_is_the_releases_everywhere() -> None:
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert skynav.__version__ == version
    res = subprocess.run([sys.executable, "-m", "skynav.cli", "--version"], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == f"skynav {version}"
    changelog = (ROOT / "CHANGELOG.md").read_text()
    assert f"## [{version}]" in changelog
