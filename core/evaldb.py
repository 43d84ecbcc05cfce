"""The evaluation database: embedded SQLite, one file, shared by every scorer of a project.

Tables:

* ``checkpoints(run, epoch, sha256, path, status, worker, claimed_at, finished_at, error)``:
  one row per checkpoint *content* (sha256 of its state.pt, from meta.json). ``status`` is
  ``claimed`` (a scorer is on it), ``done`` or ``failed`` (it did not load; never retried).
* ``scores(run, epoch, sha256, sequence, t_rel, r_rel, ate, segments, metrics, time,
  t_rel_scale_aligned, scale_fit, split, ...)``: the metrics of one checkpoint on one sequence
  (``metrics``: the full JSON incl. by length/speed). ``t_rel`` is at metric scale (no
  alignment); ``t_rel_scale_aligned`` after the least-squares scale ``scale_fit`` (gt / est), so
  a reader sees whether the error is in the shape or in the scale (``core.metrics``). ``split``
  is ``validation`` (selects the best epoch and drives retention) or ``generalisation`` (a world
  family the run never trained on: reported beside validation, never selects).
* ``nightly(night, run, epoch, sha256, store, sequence, t_rel, r_rel, ate, segments, time,
  t_rel_scale_aligned, scale_fit, ...)``: each night's numbers of ``evaluate nightly``
  (``deploy/evaluate/nightly.py``), one row per run, store and sequence.

**Metric columns.** Every metric of :mod:`core.metric_registry` is a ``REAL`` column of
``scores`` and ``nightly`` (NaN stored as NULL: no value). The KITTI ones are in the versioned
schema below; a metric registered beyond them gets its two columns when a database is opened by
a process that has it registered (NULL in the rows scored before; a process without it leaves
them alone). Readers take the columns by name, so a database with more of them reads the same.

Migrations: ``PRAGMA user_version`` is the schema version (:data:`SCHEMA_VERSION`). Opening an
older database adds what it lacks (version 1: the two scale columns, NULL in older rows: their
checkpoints were scored before the scale view existed; reports show "-"; version 2: ``split``,
``validation`` in older rows, which is what they were; version 3: the ``nightly`` table, which
``evaluate nightly`` created on its own before, and the scale columns of an older one) in one
transaction, so two services opening it at once migrate it once. A database of a newer version
is refused (:class:`EvalDBError`): its tables may mean what this code does not know, and a row
written by it could be wrong there.

A damaged database is a named error, never an ``sqlite3`` traceback (:class:`EvalDBError`, a
:class:`~core.errors.PoseConvGRUError`: the commands print it in one line and exit 1): a file
that is not SQLite (or is corrupt), one of a newer schema, one holding tables of another
program, one that cannot be opened or written, and one whose write lock another process holds
for longer than the busy timeout (:data:`BUSY_TIMEOUT_S`; :class:`EvalDBLockedError`). Nothing
is written to a database refused: it stays as it was, for its owner to look at.

Exactly once: a scorer *claims* a checkpoint with ``INSERT OR IGNORE`` on its primary key; SQLite
serialises writers, so of two racing scorers one insert wins and the other sees ``rowcount``
0 and moves on. A claim older than ``lease_s`` (its scorer died) may be taken over, and at once
when its scorer was a process of this host that no longer exists. Scores and
the ``done`` status are written in one transaction.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import socket
import sqlite3
import time
from pathlib import Path

from core import metric_registry
from core.errors import PoseConvGRUError

SCHEMA = """
CREATE TABLE IF NOT EXISTS checkpoints (
    run TEXT NOT NULL, epoch INTEGER NOT NULL, sha256 TEXT NOT NULL, path TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('claimed', 'done', 'failed')),
    worker TEXT, claimed_at REAL, finished_at REAL, error TEXT,
    PRIMARY KEY (run, epoch, sha256)
);
CREATE TABLE IF NOT EXISTS scores (
    run TEXT NOT NULL, epoch INTEGER NOT NULL, sha256 TEXT NOT NULL, sequence TEXT NOT NULL,
    t_rel REAL, r_rel REAL, ate REAL, segments INTEGER, metrics TEXT, time REAL,
    t_rel_scale_aligned REAL, scale_fit REAL, split TEXT NOT NULL DEFAULT 'validation',
    PRIMARY KEY (run, epoch, sha256, sequence)
);
CREATE TABLE IF NOT EXISTS nightly (
    night TEXT NOT NULL, run TEXT NOT NULL, epoch INTEGER NOT NULL, sha256 TEXT NOT NULL,
    store TEXT NOT NULL, sequence TEXT NOT NULL, t_rel REAL, r_rel REAL, ate REAL,
    segments INTEGER, time REAL, t_rel_scale_aligned REAL, scale_fit REAL,
    PRIMARY KEY (night, run, store, sequence)
);
"""
"""Version 3's tables (the KITTI metrics' columns included; other metrics' are added on
open, see the module docstring)."""

SCHEMA_VERSION = 3
"""0: the first schema; 1: ``scores.t_rel_scale_aligned`` and ``scores.scale_fit``; 2:
``scores.split``; 3: the ``nightly`` table (and its scale columns, which nightly added itself
before)."""

ADDED_COLUMNS = {
    "scores": (
        ("t_rel_scale_aligned", "REAL"),
        ("scale_fit", "REAL"),
        ("split", "TEXT NOT NULL DEFAULT 'validation'"),
    ),
    "nightly": (("t_rel_scale_aligned", "REAL"), ("scale_fit", "REAL")),
}
"""Columns added since a table's first version: what :func:`migrate` gives an older one."""

KEYS = {
    "scores": ("run", "epoch", "sha256", "sequence", "segments", "metrics", "time", "split"),
    "nightly": ("night", "run", "epoch", "sha256", "store", "sequence", "segments", "time"),
}
"""The columns of each table that are not metrics (every other one is a registered metric's)."""

METRIC_TABLES = ("scores", "nightly")

BUSY_TIMEOUT_S = 30.0
"""How long (s) a connection waits for another's write lock before it gives up with
:class:`EvalDBLockedError`: long enough to ride out a racing writer (a scorer's transaction takes
milliseconds). ``EvalDB(timeout_s=...)`` overrides it."""


class EvalDBError(PoseConvGRUError):
    """The eval database cannot be used: not an SQLite file or a damaged one, of a newer
    schema, another program's, not openable or not writable; the message names the file and
    says what to do."""


class EvalDBLockedError(EvalDBError):
    """Another process held the eval database's write lock for longer than the busy timeout."""


def _named(exc: sqlite3.Error, path: Path, timeout_s: float) -> EvalDBError | None:
    """The :class:`EvalDBError` an ``sqlite3`` error of the database at ``path`` means, or None
    for one that is a bug here (a wrong statement, a closed connection: left a traceback)."""
    said = str(exc)
    low = said.lower()
    if isinstance(exc, sqlite3.OperationalError) and ("locked" in low or "busy" in low):
        return EvalDBLockedError(
            f"{path}: the eval database is locked: another process held its write lock for over "
            f"{timeout_s:g} s ({said}); rerun when that one is done (`fuser {path}` names it)"
        )
    if type(exc) is sqlite3.DatabaseError or "malformed" in low or "not a database" in low:
        return EvalDBError(
            f"{path}: not an SQLite database, or a damaged one ({said}); if it is the eval "
            "database, move it aside and rerun: `evaluate serve` starts a new one and scores the "
            f"run's checkpoints again (`sqlite3 {path} .recover` may save the old rows)"
        )
    if not isinstance(exc, sqlite3.OperationalError):
        return None
    if "unable to open" in low:
        return EvalDBError(
            f"{path}: cannot be opened as a database file ({said}): is it a folder, or in one "
            "this user cannot write? Give --db a file path"
        )
    if "readonly" in low or "read-only" in low:
        return EvalDBError(
            f"{path}: the eval database is read-only ({said}); give --db a file this user can "
            "write, or make it writable (its folder too: SQLite writes its journal there)"
        )
    if "disk i/o" in low or "disk is full" in low:
        return EvalDBError(f"{path}: {said}: free space on its disk (or check it), then rerun")
    return None


@contextlib.contextmanager
def _errors_named(path: Path, timeout_s: float):
    """``sqlite3`` errors of the database at ``path`` raised as what they mean (:func:`_named`)."""
    try:
        yield
    except sqlite3.Error as exc:
        err = _named(exc, path, timeout_s)
        if err is None:
            raise
        raise err from None


def _sqlite_errors(method):
    """``method`` of :class:`EvalDB` with its ``sqlite3`` errors named (:func:`_named`)."""

    @functools.wraps(method)
    def named(self, *args, **kwargs):
        with _errors_named(self.path, self.timeout_s):
            return method(self, *args, **kwargs)

    return named


BASE_COLUMNS = {
    "checkpoints": ("run", "epoch", "sha256", "path", "status", "worker", "claimed_at",
                    "finished_at", "error"),
    "scores": tuple(c for c in KEYS["scores"] if c != "split"),
    "nightly": KEYS["nightly"],
}  # fmt: skip
"""The columns each table has had since its first version: a table of one of these names
without them is another program's."""


def refuse_foreign(con: sqlite3.Connection, path: Path) -> None:
    """:class:`EvalDBError` unless the database is empty or an eval database this code can
    write: of :data:`SCHEMA_VERSION` or older, with this module's tables (and their columns)
    and no foreign table of the same name. Reads only: call it before anything is written."""
    (found,) = con.execute("PRAGMA user_version").fetchone()
    if found > SCHEMA_VERSION:
        raise EvalDBError(
            f"{path}: eval database schema version {found}, newer than this code's "
            f"{SCHEMA_VERSION} (a newer version of the project wrote it); run that version, or "
            "give --db another file"
        )
    tables = {
        name
        for (name,) in con.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'"
        )
    }
    ours = tables & set(BASE_COLUMNS)
    if found < 0 or (tables and not ours):
        held = f"table(s) {', '.join(sorted(tables))}" if tables else "no table"
        raise EvalDBError(
            f"{path}: not an eval database (it holds {held}, none of "
            f"{', '.join(BASE_COLUMNS)}; schema version {found}); give --db the eval database, "
            "or a new file"
        )
    for table in sorted(ours):
        lacks = [c for c in BASE_COLUMNS[table] if c not in set(columns(con, table))]
        if lacks:
            raise EvalDBError(
                f"{path}: not an eval database: its table {table} lacks column(s) "
                f"{', '.join(lacks)}; give --db the eval database, or a new file"
            )


def columns(con: sqlite3.Connection, table: str) -> list[str]:
    return [row[1] for row in con.execute(f"PRAGMA table_info({table})")]


def add_columns(con: sqlite3.Connection, table: str, cols) -> list[str]:
    """``ALTER TABLE ADD COLUMN`` for each (name, type) ``table`` lacks; the ones added. Call it
    inside a write transaction: then a second process waits and finds them there."""
    have = set(columns(con, table))
    added = [name for name, _ in cols if name not in have]
    for name, kind in cols:
        if name in added:
            con.execute(f"ALTER TABLE {table} ADD COLUMN {name} {kind}")
    return added


def migrate(con: sqlite3.Connection) -> int:
    """Bring a database to :data:`SCHEMA_VERSION` (see the module docstring) and give its
    metric tables a column for every registered metric; the version it had."""
    (found,) = con.execute("PRAGMA user_version").fetchone()
    if found < SCHEMA_VERSION:
        with con:
            con.execute("BEGIN IMMEDIATE")  # one migrator at a time; the next sees it done
            (found,) = con.execute("PRAGMA user_version").fetchone()
            if found < SCHEMA_VERSION:
                for table, cols in ADDED_COLUMNS.items():
                    add_columns(con, table, cols)
                con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
    add_metric_columns(con)
    return found


def add_metric_columns(con: sqlite3.Connection) -> list[str]:
    """A ``REAL`` column in each metric table for every registered metric it lacks (in one
    write transaction, only when one is missing); the ``table.column`` names added."""
    want = [(m.name, "REAL") for m in metric_registry.registered()]

    def missing() -> bool:
        return any(
            name not in have
            for have in (set(columns(con, t)) for t in METRIC_TABLES)
            for name, _ in want
        )

    if not missing():  # the common case: no write lock for a reader
        return []
    with con:
        con.execute("BEGIN IMMEDIATE")
        return [f"{t}.{c}" for t in METRIC_TABLES for c in add_columns(con, t, want)]


def worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _dead_here(worker: str) -> bool:
    """True when ``worker`` (a :func:`worker_id`) names a process of this host that is gone."""
    host, _, pid = worker.rpartition(":")
    if host != socket.gethostname() or not pid.isdigit() or int(pid) == os.getpid():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return False


class EvalDB:
    """The eval database at ``path`` (created with its tables when there is none; an older one
    migrated). ``lease_s``: after how long another scorer's claim may be taken over;
    ``timeout_s``: how long to wait for another process's write lock (default
    :data:`BUSY_TIMEOUT_S`). Every method raises :class:`EvalDBError` for a database it cannot
    use (see the module docstring)."""

    def __init__(self, path: str | Path, lease_s: float = 3600.0, timeout_s: float | None = None):
        self.path = Path(path)
        self.lease_s = lease_s
        self.timeout_s = BUSY_TIMEOUT_S if timeout_s is None else float(timeout_s)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise EvalDBError(
                f"{self.path}: cannot make its folder ({exc.strerror or exc}); give --db a file "
                "in a folder this user can write"
            ) from None
        # autocommit off by default in sqlite3; the busy timeout rides out a racing writer
        with _errors_named(self.path, self.timeout_s):  # a folder there, a missing permission
            self.con = sqlite3.connect(self.path, timeout=self.timeout_s, isolation_level=None)
        try:
            self._open()
        except BaseException:
            self.con.close()
            raise

    @_sqlite_errors
    def _open(self) -> None:
        refuse_foreign(self.con, self.path)  # before anything is written to it
        self._wal()
        # One transaction: a service killed while creating a fresh database leaves either no
        # tables or all of them, never a ``checkpoints`` without its ``scores`` (fault sweep).
        self.con.executescript(f"BEGIN IMMEDIATE;{SCHEMA}COMMIT;")
        migrate(self.con)

    def _wal(self) -> None:
        # Switching a new database to WAL takes an exclusive lock that SQLite's busy timeout
        # does not wait for: two services opening the same fresh file at once saw "database
        # is locked" (CI). Retry for as long as the busy timeout would have waited.
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                self.con.execute("PRAGMA journal_mode=WAL")
                return
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc) or time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def close(self) -> None:
        self.con.close()

    @_sqlite_errors
    def claim(self, run: str, epoch: int, sha256: str, path: str) -> bool:
        """True when this scorer now owns the checkpoint (new, or an expired claim)."""
        now, me = time.time(), worker_id()
        cur = self.con.execute(
            "INSERT OR IGNORE INTO checkpoints (run, epoch, sha256, path, status, worker, claimed_at)"
            " VALUES (?, ?, ?, ?, 'claimed', ?, ?)",
            (run, epoch, sha256, path, me, now),
        )
        if cur.rowcount == 1:
            return True
        row = self.con.execute(
            "SELECT worker FROM checkpoints WHERE run = ? AND epoch = ? AND sha256 = ? AND "
            "status = 'claimed'",
            (run, epoch, sha256),
        ).fetchone()
        if row is not None and _dead_here(row[0]):
            # Its scorer was killed on this machine (kill -9, OOM): no need to wait out the
            # lease. Only the claim of that very worker is taken, so two scorers racing for it
            # still resolve to one.
            cur = self.con.execute(
                "UPDATE checkpoints SET worker = ?, claimed_at = ? WHERE run = ? AND epoch = ? "
                "AND sha256 = ? AND status = 'claimed' AND worker = ?",
                (me, now, run, epoch, sha256, row[0]),
            )
            if cur.rowcount == 1:
                return True
        cur = self.con.execute(
            "UPDATE checkpoints SET worker = ?, claimed_at = ? WHERE run = ? AND epoch = ? AND "
            "sha256 = ? AND status = 'claimed' AND claimed_at < ?",
            (me, now, run, epoch, sha256, now - self.lease_s),
        )
        return cur.rowcount == 1

    @_sqlite_errors
    def record(self, run: str, epoch: int, sha256: str, rows: list[dict]) -> None:
        """The scores of a claimed checkpoint, and its ``done`` status, in one transaction.
        ``rows``: per sequence, ``SequenceScore.as_dict()`` (``sequence``, ``segments``,
        ``split`` and each registered metric by name; the whole row is kept as JSON)."""
        now = time.time()
        names = metric_registry.names()
        cols = (*KEYS["scores"], *names)
        with self.con:
            self.con.execute("BEGIN IMMEDIATE")
            for r in rows:
                self.con.execute(
                    f"INSERT OR REPLACE INTO scores ({', '.join(cols)}) VALUES "
                    f"({', '.join('?' * len(cols))})",
                    (run, epoch, sha256, r["sequence"], r.get("segments"), json.dumps(r), now,
                     r.get("split") or "validation", *(finite_or_none(r.get(n)) for n in names)),
                )  # fmt: skip
            self.con.execute(
                "UPDATE checkpoints SET status = 'done', finished_at = ? WHERE run = ? AND "
                "epoch = ? AND sha256 = ?",
                (now, run, epoch, sha256),
            )

    @_sqlite_errors
    def fail(self, run: str, epoch: int, sha256: str, error: str) -> None:
        self.con.execute(
            "UPDATE checkpoints SET status = 'failed', finished_at = ?, error = ? WHERE run = ? "
            "AND epoch = ? AND sha256 = ?",
            (time.time(), error, run, epoch, sha256),
        )

    @_sqlite_errors
    def checkpoints(self, run: str | None = None) -> list[dict]:
        cols = ("run", "epoch", "sha256", "path", "status", "worker", "error")
        return self._select("checkpoints", cols, ("run", run), "run, epoch")

    @_sqlite_errors
    def scores(self, run: str | None = None) -> list[dict]:
        """Every score row (without the metrics JSON), by run, epoch and sequence: the table's
        keys and registered metrics, in the table's column order."""
        cols = self._row_columns("scores", skip=("metrics",))
        return self._select("scores", cols, ("run", run), "run, epoch, sequence")

    def _select(self, table: str, cols, where: tuple[str, object], order: str) -> list[dict]:
        """``cols`` of ``table``'s rows as dicts, ordered by ``order``; ``where = (column,
        value)`` keeps the rows of that value (None: every row)."""
        q = f"SELECT {', '.join(cols)} FROM {table}"
        column, value = where
        args: tuple = ()
        if value is not None:
            q, args = q + f" WHERE {column} = ?", (value,)
        return [
            dict(zip(cols, row, strict=True))
            for row in self.con.execute(f"{q} ORDER BY {order}", args)
        ]

    def _row_columns(self, table: str, skip: tuple[str, ...] = ()) -> list[str]:
        """``table``'s columns that rows carry: its keys and the registered metrics (a column
        of a metric this process does not know is left out), in the table's order."""
        known = set(KEYS[table]) | set(metric_registry.names())
        return [c for c in columns(self.con, table) if c in known and c not in skip]

    # -- nightly (``deploy/evaluate/nightly.py``) -------------------------------------------

    @_sqlite_errors
    def previous_night(self, night: str) -> str | None:
        """The latest night before ``night`` (names sort in time order), or None."""
        return self.con.execute(
            "SELECT MAX(night) FROM nightly WHERE night < ?", (night,)
        ).fetchone()[0]

    @_sqlite_errors
    def nightly_keys(self) -> list[str]:
        """The keys a night's row has, in the table's column order (without ``time``, which
        :meth:`record_night` stamps)."""
        return self._row_columns("nightly", skip=("time",))

    @_sqlite_errors
    def night_value(self, night: str, run: str, store: str, sequence: str, metric: str):
        """``metric`` of (run, store, sequence) on ``night``; None without a row or value."""
        got = self.con.execute(
            f"SELECT {_metric_column(metric)} FROM nightly WHERE night = ? AND run = ? AND "
            "store = ? AND sequence = ?",
            (night, run, store, sequence),
        ).fetchone()
        return got[0] if got else None

    @_sqlite_errors
    def best_night_value(self, run: str, store: str, sequence: str, metric: str):
        """The best ``metric`` of (run, store, sequence) over every recorded night (the lowest,
        or the highest for a metric where higher is better); None without one."""
        how = "MIN" if metric_registry.get(metric).better != "higher" else "MAX"
        return self.con.execute(
            f"SELECT {how}({_metric_column(metric)}) FROM nightly WHERE run = ? AND store = ? "
            "AND sequence = ?",
            (run, store, sequence),
        ).fetchone()[0]

    @_sqlite_errors
    def record_night(self, rows: list[dict]) -> None:
        """A night's rows (each with the :meth:`nightly_keys`; a metric it lacks is NULL), in
        one transaction; an earlier row of the same night, run, store and sequence is
        replaced."""
        cols = (*KEYS["nightly"], *metric_registry.names())
        with self.con:
            self.con.execute("BEGIN IMMEDIATE")
            for row in rows:
                self.con.execute(
                    f"INSERT OR REPLACE INTO nightly ({', '.join(cols)}) VALUES "
                    f"({', '.join('?' * len(cols))})",
                    tuple(time.time() if c == "time" else row.get(c) for c in cols),
                )

    @_sqlite_errors
    def nightly_rows(self, night: str | None = None) -> list[dict]:
        """The recorded nights' rows (``night``: that one's only), by night, run, store and
        sequence."""
        cols = self._row_columns("nightly")
        return self._select("nightly", cols, ("night", night), "night, run, store, sequence")

    @_sqlite_errors
    def retention(self, run: str) -> tuple[dict[int, float], set[int]]:
        """What checkpoint retention needs (``trainer.checkpoint.prune``): the mean t_rel of
        every scored epoch, and the epochs this database is finished with (done or failed)."""
        scores = {
            int(e): float(t)
            for e, t in self.con.execute(
                "SELECT epoch, AVG(t_rel) FROM scores WHERE run = ? AND t_rel IS NOT NULL "
                "AND split = 'validation' GROUP BY epoch, sha256",
                (run,),
            )
        }
        settled = {
            int(e)
            for (e,) in self.con.execute(
                "SELECT epoch FROM checkpoints WHERE run = ? AND status IN ('done', 'failed')",
                (run,),
            )
        }
        return scores, settled

    @_sqlite_errors
    def best_epoch(self, run: str) -> tuple[int, float] | None:
        """(epoch, mean t_rel over its validation sequences) of the run's best scored checkpoint
        (generalisation scores never select). On the
        metric-scale t_rel, not the scale-aligned one: deployed, the model's trajectory is used
        as it comes out, with no ground truth to fit a scale to, so its scale is part of what is
        selected for."""
        row = self.con.execute(
            "SELECT epoch, AVG(t_rel) AS t FROM scores WHERE run = ? AND t_rel IS NOT NULL "
            "AND split = 'validation' GROUP BY epoch, sha256 ORDER BY t ASC, epoch ASC LIMIT 1",
            (run,),
        ).fetchone()
        return None if row is None else (int(row[0]), float(row[1]))


def _metric_column(name: str) -> str:
    """``name`` as a column to put in SQL: a registered metric (so a name from a config file is
    never SQL), whose name is an identifier (``Metric`` checks)."""
    return metric_registry.get(name).name


def finite_or_none(v) -> float | None:
    """A metric as SQLite stores it: NaN (a sequence too short for any segment) -> NULL."""
    return None if v is None or v != v else float(v)
