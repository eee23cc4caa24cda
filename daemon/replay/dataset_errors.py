"""Errors for bad datasets: they name the file, the row and the column."""

from __future__ import annotations

from pathlib import Path


class DatasetError(ValueError):
    """A dataset problem, located as precisely as possible (file, 1-based data row, column)."""

    def __init__(
        self, path: str | Path, message: str, row: int | None = None, column: str | None = None
    ) -> None:
        where = str(path)
        if row is not None:
            where += f", row {row}"
        if column is not None:
            where += f", column {column!r}"
        super().__init__(f"{where}: {message}")
        self.path = str(path)
        self.row = row
        self.column = column


class SkipCounter:
    """Counts rows skipped under ``--skip-bad``, by reason, and keeps the first few messages."""

    def __init__(self, skip_bad: bool) -> None:
        self.skip_bad = skip_bad
        self.count = 0
        self.examples: list[str] = []

    def handle(self, err: DatasetError) -> None:
        """Raise ``err`` unless skipping is allowed; then count it."""
        if not self.skip_bad:
            raise err
        self.count += 1
        if len(self.examples) < 10:
            self.examples.append(str(err))
