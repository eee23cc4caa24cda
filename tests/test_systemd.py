"""The files under systemd/: unit, udev rule, sysusers entry, example configuration.

The unit is checked by systemd's own tools (``systemd-analyze verify`` and ``security``), the
sysusers entry by ``systemd-sysusers`` into a scratch root, the configuration by
``skynav.config.load``, and the udev rule against the rule grammar of udev(7), written out plainly
below. Tests that need a systemd tool skip when it is missing (Debian package: ``systemd``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from skynav import config

REPO = Path(__file__).resolve().parents[1]
SYSTEMD_DIR = REPO / "systemd"
UNIT = SYSTEMD_DIR / "skynav.service"
RULES = SYSTEMD_DIR / "99-skylight.rules"
SYSUSERS = SYSTEMD_DIR / "sysusers-skynav.conf"
EXAMPLE_CONFIG = SYSTEMD_DIR / "skynav.toml"

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze not installed (Debian package: systemd)")


def unit_settings(text: str) -> dict[str, dict[str, list[str]]]:
    """Section -> key -> values in order; a unit may repeat a key, and an empty value resets."""
    out: dict[str, dict[str, list[str]]] = {}
    section = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            out.setdefault(section, {})
            continue
        key, _, value = line.partition("=")
        values = out[section].setdefault(key.strip(), [])
        if value.strip():
            values.append(value.strip())
        else:
            values.clear()
    return out


SETTINGS = unit_settings(UNIT.read_text(encoding="utf-8"))
SERVICE = SETTINGS["Service"]


def one(key: str) -> str:
    (value,) = SERVICE[key]
    return value


def verifiable_copy(tmp_path: Path, extra_service_line: str = "") -> Path:
    """The unit with ExecStart pointing at an executable that exists here.

    ``systemd-analyze verify`` fails when the ExecStart binary is missing, and
    /opt/skynav/venv/bin/skynav exists only on a rover; the arguments are kept. The copy keeps the
    unit's name, which verify also checks.
    """
    script = Path(sys.executable).with_name("skynav")
    exe = script if os.access(script, os.X_OK) else Path(sys.executable)
    text = UNIT.read_text(encoding="utf-8")
    text, count = re.subn(r"^ExecStart=\S+", f"ExecStart={exe}", text, flags=re.MULTILINE)
    assert count == 1
    if extra_service_line:
        text = text.replace("[Service]\n", f"[Service]\n{extra_service_line}\n", 1)
    copy = tmp_path / UNIT.name
    copy.write_text(text, encoding="utf-8")
    return copy


def run(*args: str | Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "SYSTEMD_COLORS": "0", "SYSTEMD_PAGER": "", "LC_ALL": "C.UTF-8"}
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=60,
                          env=env, check=False)


def analyze(*args: str | Path) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return run(ANALYZE, *args)


# --- the unit -------------------------------------------------------------------------------------


@needs_analyze
def test_verify_reports_nothing(tmp_path: Path) -> None:
    # verify exits 0 on unknown keys and bad values, printing them on stderr: both must be empty.
    result = analyze("verify", verifiable_copy(tmp_path))
    assert (result.returncode, result.stderr, result.stdout) == (0, "", "")


@needs_analyze
def test_verify_would_catch_an_unknown_key(tmp_path: Path) -> None:
    # The control for the test above: the same check sees a misspelt key.
    result = analyze("verify", verifiable_copy(tmp_path, "ProtectSytem=strict"))
    assert "ProtectSytem" in result.stderr


def _security(unit: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    result = analyze("security", "--offline=yes", *extra, unit)
    if result.returncode != 0 and "--offline" in result.stderr:
        pytest.skip("systemd-analyze security --offline needs systemd >= 250")
    assert result.returncode == 0, result.stderr
    return result


@needs_analyze
def test_security_exposure_at_most_2_5(tmp_path: Path) -> None:
    out = _security(verifiable_copy(tmp_path)).stdout
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", out)
    assert match, out
    exposure = float(match.group(1))
    assert exposure <= 2.5, out


@needs_analyze
def test_security_sees_the_required_hardening(tmp_path: Path) -> None:
    report = json.loads(_security(verifiable_copy(tmp_path), "--json=short").stdout)
    is_set = {item["name"]: item["set"] for item in report}
    required = [
        "User=/DynamicUser=", "NoNewPrivileges=", "AmbientCapabilities=", "ProtectSystem=",
        "ProtectHome=", "PrivateTmp=", "ProtectKernelTunables=", "ProtectKernelModules=",
        "ProtectKernelLogs=", "ProtectControlGroups=", "ProtectClock=", "ProtectHostname=",
        "RestrictRealtime=", "RestrictSUIDSGID=", "LockPersonality=", "SystemCallArchitectures=",
        "NotifyAccess=", "CapabilityBoundingSet=~CAP_SYS_ADMIN",
        "CapabilityBoundingSet=~CAP_NET_ADMIN",
        "RestrictNamespaces=~user", "RestrictNamespaces=~mnt", "SystemCallFilter=~@privileged",
        "SystemCallFilter=~@mount", "RestrictAddressFamilies=~AF_PACKET",
        "RestrictAddressFamilies=~…",
    ]
    assert [name for name in required if not is_set.get(name)] == []
    # Deliberately off (comments in the unit say why): W+X pages for numba's JIT, devices, groups.
    assert is_set["MemoryDenyWriteExecute="] is False
    assert is_set["PrivateDevices="] is False
    assert is_set["PrivateUsers="] is False


def test_service_contract() -> None:
    assert one("Type") == "notify"
    assert one("NotifyAccess") == "main"
    assert one("WatchdogSec") == "5"
    assert one("Restart") == "on-failure"
    assert one("TimeoutStopSec") == "5"
    assert (one("User"), one("Group")) == ("skynav", "skynav")
    assert one("ExecStart").split()[1:] == ["run", "--config", str(config.DEFAULT_PATH)]
    assert SERVICE["CapabilityBoundingSet"] == [] and SERVICE["AmbientCapabilities"] == []
    assert "MemoryDenyWriteExecute" not in SERVICE
    assert one("DevicePolicy") == "closed"
    allowed = {v.split()[0] for v in SERVICE["DeviceAllow"]}
    assert {"char-ttyUSB", "char-ttyACM", "char-i2c", "char-video4linux",
            "char-usb_device"} <= allowed
    assert set(one("RestrictAddressFamilies").split()) == {"AF_UNIX", "AF_INET", "AF_INET6",
                                                           "AF_NETLINK"}


def test_paths_agree_between_unit_and_configuration() -> None:
    state_dir = Path("/var/lib") / one("StateDirectory")
    env = dict(v.split("=", 1) for v in SERVICE["Environment"])
    assert Path(env["NUMBA_CACHE_DIR"]).parent == state_dir
    cfg = config.load(EXAMPLE_CONFIG)
    assert Path(cfg["vehicle"]["state_dir"]) == state_dir
    assert config.DEFAULT_PATH.parent == Path("/etc") / one("ConfigurationDirectory")


# --- the example configuration --------------------------------------------------------------------


def test_example_configuration_loads_and_covers_every_section() -> None:
    import tomllib

    cfg = config.load(EXAMPLE_CONFIG)  # raises ConfigError naming the key on any problem
    assert cfg.source == str(EXAMPLE_CONFIG)
    raw = tomllib.loads(EXAMPLE_CONFIG.read_text(encoding="utf-8"))
    assert set(config.SCHEMA) | {"model"} == set(raw)
    # Every section is shown, so the example doubles as a map of the configuration.
    for section, keys in raw.items():
        if section != "model":
            assert set(keys) <= set(config.SCHEMA[section]), section


# --- the udev rule --------------------------------------------------------------------------------

# udev(7): a rule is comma-separated KEY[{attr}]OP"value" pairs; match keys take == or !=,
# assignment keys take =, +=, -= or :=.
_MATCH_KEYS = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "NAME", "SYMLINK", "SUBSYSTEM",
               "SUBSYSTEMS", "DRIVER", "DRIVERS", "ATTR", "ATTRS", "SYSCTL", "TAG", "TAGS", "ENV",
               "CONST", "TEST", "PROGRAM", "RESULT"}
_ASSIGN_KEYS = {"NAME", "SYMLINK", "OWNER", "GROUP", "MODE", "SECLABEL", "ATTR", "SYSCTL", "ENV",
                "TAG", "RUN", "LABEL", "GOTO", "IMPORT", "OPTIONS"}
_PAIR = re.compile(r'\s*([A-Z]+)(?:\{([^}]+)\})?\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(?:,|$)')


def parse_udev_rule(line: str) -> list[tuple[str, str | None, str, str]]:
    pairs = []
    pos = 0
    while pos < len(line):
        m = _PAIR.match(line, pos)
        assert m, f"not udev syntax at {line[pos:]!r}"
        key, attr, op, value = m.groups()
        keys = _MATCH_KEYS if op in ("==", "!=") else _ASSIGN_KEYS
        kind = "match" if op in ("==", "!=") else "assignment"
        assert key in keys, f"{key}{op} is not a udev {kind}"
        pairs.append((key, attr, op, value))
        pos = m.end()
    return pairs


def rule_lines() -> tuple[list[str], list[str]]:
    active, commented = [], []
    for raw in RULES.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if line.startswith("# SUBSYSTEM"):
            commented.append(line[2:])
        elif line and not line.startswith("#"):
            active.append(line)
    return active, commented


def test_udev_rule_makes_dev_skylight_for_dialout() -> None:
    active, commented = rule_lines()
    assert len(active) == 1 and commented
    for line in active + commented:
        pairs = {(k, a, op): v for k, a, op, v in parse_udev_rule(line)}
        assert pairs[("SUBSYSTEM", None, "==")] == "tty"
        assert re.fullmatch(r"[0-9a-f]{4}", pairs[("ATTRS", "idVendor", "==")])
        assert re.fullmatch(r"[0-9a-f]{4}", pairs[("ATTRS", "idProduct", "==")])
        assert pairs[("SYMLINK", None, "+=")] == "skylight"
        assert pairs[("GROUP", None, "=")] == "dialout"
        assert pairs[("MODE", None, "=")] == "0660"
    # The daemon's default port is the link, and the unit grants the group.
    assert config.SCHEMA["skylight"]["port"].default == "/dev/skylight"
    assert config.load(EXAMPLE_CONFIG)["skylight"]["port"] == "/dev/skylight"
    assert "dialout" in one("SupplementaryGroups").split()


def test_udev_grammar_check_rejects_broken_rules() -> None:
    # The control for the rule test: the hand-written grammar is strict enough to fail.
    for bad in ['SUBSYSTEM="tty", SYMLINK+="skylight"',  # assignment to a match-only key
                'SUBSYSTEM=="tty" SYMLINK+="skylight"',  # missing comma
                'SUBSYSTEM=="tty", MODE=0660']:  # unquoted value
        with pytest.raises(AssertionError):
            parse_udev_rule(bad)


def test_udevadm_verify_when_available() -> None:
    udevadm = shutil.which("udevadm")
    if udevadm is None or "verify" not in run(udevadm, "--help").stdout:
        pytest.skip("udevadm verify needs systemd >= 254 (Debian package: udev)")
    result = run(udevadm, "verify", RULES)
    assert result.returncode == 0, result.stdout + result.stderr


# --- the sysusers entry ---------------------------------------------------------------------------


def test_sysusers_creates_the_user_and_every_supplementary_group(tmp_path: Path) -> None:
    sysusers = shutil.which("systemd-sysusers")
    if sysusers is None:
        pytest.skip("systemd-sysusers not installed (Debian package: systemd)")
    if os.geteuid() != 0:
        pytest.skip("systemd-sysusers --root writes root-owned files: needs root")
    etc = tmp_path / "etc"
    etc.mkdir()
    # A distribution that already has group video (Debian's GID 44): its GID must stay.
    (etc / "passwd").write_text("root:x:0:0:root:/root:/bin/sh\n")
    (etc / "group").write_text("root:x:0:\nvideo:x:44:\n")
    with SYSUSERS.open("rb") as conf:
        result = subprocess.run([sysusers, f"--root={tmp_path}", "-"], stdin=conf,
                                capture_output=True, text=True, timeout=60, check=False)
    assert result.returncode == 0, result.stderr
    users = {f[0]: f for f in (ln.split(":") for ln in (etc / "passwd").read_text().splitlines())}
    groups = {f[0]: f for f in (ln.split(":") for ln in (etc / "group").read_text().splitlines())}
    _, _, uid, gid, _, home, shell = users["skynav"]
    assert 0 < int(uid) < 1000 and groups["skynav"][2] == gid  # a system user with its own group
    assert Path(home) == Path("/var/lib") / one("StateDirectory")
    assert shell.endswith("nologin")
    assert set(one("SupplementaryGroups").split()) <= set(groups)
    assert groups["video"][2] == "44"
