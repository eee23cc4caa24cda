"""Exit statuses that mean something to systemd: 2 configuration, 3 unusable install, 1 runtime
fault (restarted), 0 a clean stop. Each through the real entry point or the real supervisor."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest
from skynav import config, exit_codes
from skynav.hil.rig import SimRig
from skynav.hil.rover_sim import SimConfig
from skynav.hil.simulate import simulated_config
from skynav.supervisor import Supervisor


def _run_cli(*args: str, env_extra: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    import os

    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "skynav.cli", *args], capture_output=True,
                          text=True, timeout=180, env=env)


def _quiet_config(tmp_path: Path) -> Path:
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        f'[vehicle]\nstate_dir = "{tmp_path / "state"}"\n[skylight]\nsource = "none"\n'
        '[camera]\nsource = "none"\n[mavlink]\nenabled = false\n[zenoh]\nenabled = false\n'
    )
    (tmp_path / "state").mkdir()
    return cfg


def test_configuration_error_is_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[publisher]\nrate_hz = 1000\n")
    res = _run_cli("run", "--config", str(bad), "--duration", "1")
    assert res.returncode == exit_codes.CONFIG_ERROR
    assert "Traceback" not in res.stderr


def test_a_missing_dependency_is_3_and_one_line(tmp_path: Path) -> None:
    # A real broken install: a module of the same name that fails to import shadows zenoh.
    shadow = tmp_path / "shadow"
    (shadow / "zenoh").mkdir(parents=True)
    (shadow / "zenoh" / "__init__.py").write_text("raise ImportError('libzenohc.so: not found')\n")
    res = _run_cli("run", "--config", str(_quiet_config(tmp_path)), "--duration", "1",
                   env_extra={"PYTHONPATH": str(shadow)})
    assert res.returncode == exit_codes.UNUSABLE_INSTALL, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "eclipse-zenoh" in lines[0] and "libzenohc.so" in lines[0]


def test_a_clean_stop_is_0(tmp_path: Path) -> None:
    res = _run_cli("run", "--config", str(_quiet_config(tmp_path)), "--duration", "1")
    assert res.returncode == exit_codes.OK, res.stderr


def _sim_supervisor(tmp_path: Path, duration_s: float) -> tuple[SimRig, Supervisor]:
    rig = SimRig(SimConfig(seed=4, laps=1, side_m=15.0), tmp_path / "sim")
    cfg = simulated_config(config.from_dict({}), rig, tmp_path / "sim")
    sup = Supervisor(cfg, duration_s=duration_s, simulator=rig)
    return rig, sup


@pytest.mark.slow
def test_a_core_that_fails_on_every_frame_is_a_runtime_fault(tmp_path: Path) -> None:
    rig, sup = _sim_supervisor(tmp_path, 30.0)

    async def scenario() -> int:
        task = asyncio.create_task(sup.run())
        while sup.core is None:
            await asyncio.sleep(0.05)

        def broken(*a, **k):
            raise FloatingPointError("a broken kernel")

        sup.core.nav.step = broken
        return await task

    rig.start()
    try:
        code = asyncio.run(asyncio.wait_for(scenario(), 60.0))
    finally:
        rig.stop()
    assert code == exit_codes.RUNTIME_FAULT
    assert sup.core is not None and sup.core.steps == 0  # stopped long before the 30 s were up


@pytest.mark.slow
def test_map_rows_the_full_disk_refused_at_shutdown_are_journaled_in_ram_with_status_75(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The map lives on a real, small filesystem that fills up while mapping, and the daemon runs
    outside systemd (no $RUNTIME_DIRECTORY): the rows the full disk refused at the end go to the
    user's runtime directory (RAM), the exit status is 75 as docs/map-store.md says, and the next
    open of the map replays them. (Before: no journal anywhere, the rows lost, exit status 1.)"""

    from map_testing import fill, tiny_tmpfs
    from skynav.map_store import MapStore

    monkeypatch.delenv("RUNTIME_DIRECTORY", raising=False)
    xdg = tmp_path / "xdg"
    xdg.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(xdg))
    with tiny_tmpfs(tmp_path / "disk", "2M") as disk:
        rig = SimRig(SimConfig(seed=4, laps=1, side_m=15.0), tmp_path / "sim")
        cfg = simulated_config(config.from_dict({}), rig, disk)
        sup = Supervisor(cfg, duration_s=8.0, simulator=rig)

        async def scenario() -> tuple[int, object]:
            task = asyncio.create_task(sup.run())
            while sup.core is None or sup.core.steps < 5:
                await asyncio.sleep(0.05)
            filler = fill(disk)  # the disk is full from now on
            return await task, filler

        rig.start()
        try:
            code, filler = asyncio.run(scenario())
        finally:
            rig.stop()
        result = sup.core.close_result if sup.core is not None else None
        assert result is not None and not result.committed, result
        assert code == exit_codes.MAP_JOURNALED, result
        assert result.journal is not None and result.journal.parent == xdg / "skynav"
        filler.unlink()  # type: ignore[attr-defined]
        with MapStore.open(cfg.map.path, vehicle=cfg.vehicle.name,
                           spill_dirs=[xdg / "skynav", disk]) as store:
            assert store.stats()["journal_rows_replayed"] > 0
        assert not list((xdg / "skynav").glob("*.pending.json"))


def test_a_stop_while_the_camera_searches_is_0_not_an_abort(tmp_path: Path) -> None:
    """The default camera (DepthAI) without a device: the daemon used to stop with a thread inside
    DepthAI's device search, which finalization ended with std::terminate (exit 134 in 5 runs of
    6, a core dump under systemd)."""
    pytest.importorskip("depthai")
    cfg = tmp_path / "c.toml"
    cfg.write_text(
        f'[vehicle]\nstate_dir = "{tmp_path / "state"}"\n'
        f'[skylight]\nport = "{tmp_path / "ttyUSB9"}"\n'  # unplugged: retried
        '[mavlink]\nenabled = false\n[zenoh]\nenabled = false\n'  # camera: the default
    )
    (tmp_path / "state").mkdir()
    for duration in ("1", "2"):
        res = _run_cli("run", "--config", str(cfg), "--duration", duration)
        assert res.returncode == exit_codes.OK, res.stderr[-2000:]
        assert "terminate called" not in res.stderr


def test_a_call_still_blocked_at_exit_ends_the_process_without_an_abort() -> None:
    """The last resort for a wedged driver call: the command exits with main's status without
    finalization (which can abort inside the C++ library, as the test above showed for a search
    left running) and says what it abandoned."""
    pytest.importorskip("depthai")
    script = (
        "import time, depthai as dai\n"
        "from skynav import cli\n"
        "from skynav.drivers.worker import WorkerThread, busy_workers\n"
        "w = WorkerThread('cam-wedged')\n"
        "w.submit(lambda: [dai.Device.getAllAvailableDevices() for _ in range(40)])\n"
        "while not busy_workers():\n"
        "    time.sleep(0.01)\n"
        "time.sleep(0.2)\n"
        "cli.main = lambda argv=None: 0\n"
        "cli.console_main()\n"
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "still blocked (cam-wedged): abandoned" in res.stderr
    assert "terminate called" not in res.stderr


@pytest.mark.parametrize("value", ["0", "-5", "nan", "inf", "ten"])
def test_a_duration_that_is_not_a_positive_number_is_a_usage_error(value: str, capsys) -> None:
    from skynav import cli

    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "--simulate", "--duration", value])
    assert exc.value.code == exit_codes.CONFIG_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("skynav run: error: argument --duration:"), err


@pytest.mark.parametrize("argv", [
    ["--log-format", "json", "--log-level", "debug", "run"],
    ["run", "--log-format", "json", "--log-level", "debug"],
    ["--log-level", "debug", "run", "--log-format", "json"],
])
def test_the_logging_options_work_before_and_after_the_command(argv: list[str]) -> None:
    from skynav import cli

    args = cli.build_parser().parse_args(argv)
    assert (args.log_format, args.log_level) == ("json", "debug")
    default = cli.build_parser().parse_args(["config", "check", "x.toml"])
    assert (default.log_format, default.log_level) == ("text", "info")


def test_running_without_any_configuration_file_says_so(tmp_path: Path, monkeypatch,
                                                         caplog) -> None:
    import logging

    from skynav import cli

    monkeypatch.setattr(config, "DEFAULT_PATH", tmp_path / "etc" / "skynav.toml")
    with caplog.at_level(logging.WARNING, logger="skynav"):
        cfg = cli._load_config(None, warn_defaults=True)
    assert cfg.source == "defaults"
    assert any("no configuration file" in r.getMessage() and "built-in defaults" in
               r.getMessage() for r in caplog.records)
    caplog.clear()
    cli._load_config(None)  # `config show`, `--simulate`: the defaults are what was asked for
    assert not caplog.records
