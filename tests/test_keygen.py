"""``skynav keygen``: the install step that makes the Zenoh signing key (docs/install.md)."""

from __future__ import annotations

import grp
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from skynav.keygen import KeygenError, write_key
from skynav.outputs.zenoh_output import ZenohOutput
from skynav.outputs.zenoh_session import load_signing_key
from skynav.outputs.zenoh_signing import Signer, Verifier

REPO = Path(__file__).resolve().parents[1]


def test_the_install_step_is_documented() -> None:
    page = (REPO / "docs" / "install.md").read_text(encoding="utf-8")
    assert "sudo /opt/skynav/venv/bin/skynav keygen /etc/skynav/zenoh.key --group skynav" in page


def test_keygen_writes_a_private_random_key_the_daemon_loads(tmp_path: Path) -> None:
    group = grp.getgrgid(os.getegid()).gr_name
    key_file = tmp_path / "zenoh.key"
    res = subprocess.run([sys.executable, "-m", "skynav.cli", "keygen", str(key_file),
                          "--group", group], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    st = key_file.stat()
    assert stat.S_IMODE(st.st_mode) == 0o640 and st.st_gid == os.getegid()
    text = key_file.read_text()
    assert len(text) == 65 and text.endswith("\n")
    key = bytes.fromhex(text.strip())  # the format, read here independently of the loader
    assert len(key) == 32 and load_signing_key(str(key_file)) == key
    second = write_key(tmp_path / "other.key")
    assert load_signing_key(str(second)) != key  # random, not a constant
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.key", "zenoh.key"]  # no temp
    # a sample signed with it verifies with the same file on a station, and not with another key
    attachment = Signer("0123", "rover1", key).for_publication("skynav/rover1/heading", b"x")
    assert Verifier({"rover1": load_signing_key(str(key_file))}).verify(
        "skynav/rover1/heading", b"x", attachment).signed
    with pytest.raises(ValueError):
        Verifier({"rover1": load_signing_key(str(second))}).verify(
            "skynav/rover1/heading", b"x", attachment)


def test_keygen_never_replaces_a_key_by_accident(tmp_path: Path) -> None:
    key_file = tmp_path / "zenoh.key"
    first = load_signing_key(str(write_key(key_file)))
    with pytest.raises(KeygenError, match="exists: keep it, or replace it with --force"):
        write_key(key_file)
    assert load_signing_key(str(key_file)) == first
    res = subprocess.run([sys.executable, "-m", "skynav.cli", "keygen", str(key_file)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "exists" in res.stderr
    assert load_signing_key(str(write_key(key_file, force=True))) != first
    (tmp_path / "link.key").symlink_to(key_file)
    with pytest.raises(KeygenError, match="not a regular file"):
        write_key(tmp_path / "link.key", force=True)
    with pytest.raises(KeygenError, match="group 'no-such-group-here' does not exist"):
        write_key(tmp_path / "new.key", group="no-such-group-here")


def test_an_unsigned_output_says_so_at_open(caplog: pytest.LogCaptureFixture) -> None:
    from skynav.outputs.zenoh_session import ZenohSessionConfig
    from zenoh_testkit import free_port, vehicle_id

    out = ZenohOutput(vehicle_id(), ZenohSessionConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    with caplog.at_level("WARNING"):
        out.open()
        out.close()
    assert any("samples are not signed" in r.getMessage() and "skynav keygen" in r.getMessage()
               for r in caplog.records)
