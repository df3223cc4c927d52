"""The results table: one row per case in SQLite, appended as cases finish.

``results.sqlite`` in the study's output folder holds the table ``cases`` (one row per case,
the columns of :func:`usoctl.study.runner.columns`, ``case_index`` its key) and ``meta`` (the
study file's digest, so that a folder is resumed only by the study that made it). Each row is
committed on its own (write-ahead log): a killed study keeps every row it had written, and a
rerun of the same command runs only the cases without a row.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ..errors import ConfigError, DataError
from .runner import TIMING_COLUMNS, columns
from .spec import Study

#: The table's file in the output folder.
RESULTS_FILE = "results.sqlite"


def _sql_type(name: str) -> str:
    return "INTEGER PRIMARY KEY" if name == "index" else ""


def _quoted(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


class ResultStore:
    """The results table of one study in ``folder``.

    Args:
        folder: The study's output folder (created).
        study: The study; a folder made by another study file is refused.

    Raises:
        ConfigError: the folder's table belongs to another study file.
        DataError: the table cannot be opened.
    """

    def __init__(self, folder: str | Path, study: Study):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / RESULTS_FILE
        self.columns = columns()
        try:
            self._db = sqlite3.connect(self.path, timeout=30.0)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            cols = ", ".join(f"{_quoted(c)} {_sql_type(c)}".strip() for c in self.columns)
            self._db.execute(f"CREATE TABLE IF NOT EXISTS cases ({cols})")
            self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
            self._db.commit()
            found = dict(self._db.execute("SELECT key, value FROM meta").fetchall())
        except sqlite3.Error as e:
            raise DataError(f"{self.path}: cannot open the results table: {e}") from e
        mine = {"digest": study.digest, "seed": str(study.seed), "study": study.source}
        if found and found.get("digest") != study.digest:
            raise ConfigError(
                f"{self.path} holds the results of another study file ({found.get('study')}, "
                f"seed {found.get('seed')}); allowed: the same study file, or another --out"
            )
        if not found:
            self._db.executemany("INSERT INTO meta VALUES (?, ?)", sorted(mine.items()))
            self._db.commit()

    def done(self) -> set[int]:
        """Indices of the cases that have a row."""
        return {int(r[0]) for r in self._db.execute('SELECT "index" FROM cases')}

    def append(self, row: dict[str, Any]) -> None:
        """Write one case's row and commit it (a row already there is replaced)."""
        values = [_cell(row.get(c)) for c in self.columns]
        marks = ", ".join("?" for _ in self.columns)
        self._db.execute(f"INSERT OR REPLACE INTO cases VALUES ({marks})", values)
        self._db.commit()

    def rows(self) -> list[dict[str, Any]]:
        """Every row, by case index."""
        cur = self._db.execute('SELECT * FROM cases ORDER BY "index"')
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r, strict=True)) for r in cur.fetchall()]

    def close(self) -> None:
        self._db.close()


def _cell(value: Any) -> Any:
    """A value as SQLite stores it (bools as 0/1, anything else non-scalar as JSON)."""
    if value is None or isinstance(value, (int, float, str)):
        return value
    if hasattr(value, "item"):
        return value.item()
    return json.dumps(value)


def deterministic(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows without the columns that depend on the machine's timing
    (:data:`usoctl.study.runner.TIMING_COLUMNS`): what two runs of a study must agree on."""
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def read_results(folder: str | Path) -> list[dict[str, Any]]:
    """The rows of a study's output folder, by case index.

    Raises:
        DataError: the folder has no results table.
    """
    path = Path(folder) / RESULTS_FILE
    if not path.is_file():
        raise DataError(f"{path}: no results table (run usoctl study first)")
    db = sqlite3.connect(path)
    try:
        cur = db.execute('SELECT * FROM cases ORDER BY "index"')
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r, strict=True)) for r in cur.fetchall()]
    finally:
        db.close()
