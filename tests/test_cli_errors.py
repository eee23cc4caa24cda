"""``skynav replay`` and ``skynav eval`` on bad input: one error line naming the file, an exit
code, no traceback, and no empty output folder left behind; an interrupted replay says what it
wrote."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from skynav import cli
from skynav.replay.generic_dataset import REQUIRED_COLUMNS


def _binary(path: Path, header: str = "") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(header.encode() + b"\n" + bytes(range(128, 256)) * 20)


@pytest.mark.parametrize("header", ["", ",".join(REQUIRED_COLUMNS)],
                         ids=["all binary", "binary after a good header"])
def test_a_binary_frames_csv_is_one_error_line(tmp_path: Path, capsys, header: str) -> None:
    _binary(tmp_path / "ds" / "frames.csv", header)
    out = tmp_path / "out"
    assert cli.main(["replay", str(tmp_path / "ds"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.strip()]
    assert len(errors) == 1 and "ERROR" in errors[0] and "frames.csv" in errors[0], err
    assert "UTF-8" in errors[0] and "Traceback" not in err
    assert not out.exists()


def test_eval_of_a_missing_folder_is_one_error_line(tmp_path: Path, capsys) -> None:
    out = tmp_path / "report"
    assert cli.main(["eval", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert "no such replay output folder" in capsys.readouterr().err and not out.exists()


def test_eval_of_a_folder_that_is_no_replay_leaves_no_folder(tmp_path: Path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    out = tmp_path / "report"
    assert cli.main(["eval", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "metrics.json" in capsys.readouterr().err and not out.exists()


def test_an_existing_output_folder_is_kept(tmp_path: Path) -> None:
    _binary(tmp_path / "ds" / "frames.csv")
    out = tmp_path / "out"
    out.mkdir()
    assert cli.main(["replay", str(tmp_path / "ds"), "--out", str(out)]) == 2
    assert out.is_dir()  # the user's, even empty


def test_an_interrupted_replay_says_what_was_written(tmp_path: Path, capsys,
                                                     monkeypatch) -> None:
    import skynav.replay.cli as replay_cli

    def interrupted(args) -> int:
        Path(args.out).mkdir()
        raise KeyboardInterrupt

    monkeypatch.setattr(replay_cli, "replay", interrupted)
    out = tmp_path / "out"
    assert cli.main(["replay", str(tmp_path), "--out", str(out)]) == 130
    assert f"replay interrupted: nothing was written to {out}" in capsys.readouterr().err
    assert not out.exists()

    def partly(args) -> int:
        Path(args.out).mkdir()
        (Path(args.out) / "frames.csv").write_text("x\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(replay_cli, "replay", partly)
    assert cli.main(["replay", str(tmp_path), "--out", str(out)]) == 130
    assert f"{out} holds frames.csv" in capsys.readouterr().err and out.is_dir()
    os.remove(out / "frames.csv")
