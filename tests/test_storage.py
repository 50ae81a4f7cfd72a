"""Opening a storage (issue 19, items 3, 6 and 7): a half-made schema is completed or repaired,
a SQLite target is checked before any file is made, a command that only reads creates nothing,
and the SQLite lock file names its holder with a bounded wait."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from tuning_helpers import cli, count_complete, write_study

from ehstune.cli import main
from ehstune.errors import ConfigError, StorageError
from ehstune.tune import sqlitelock
from ehstune.tune.schema import missing_schema
from ehstune.tune.storage import open_storage


def _objects(db: Path) -> set[tuple[str, str]]:
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
        rows = conn.execute("SELECT type, name FROM sqlite_master WHERE name NOT LIKE 'sqlite_%'")
        return {(t, n) for t, n in rows}


def _with_trials(db: Path, n: int = 3) -> None:
    s = optuna.create_study(storage=open_storage(f"sqlite:///{db}"), study_name="s")
    s.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=n)


def test_a_schema_missing_an_index_is_repaired_and_keeps_its_trials(tmp_path: Path) -> None:
    db = tmp_path / "study.db"
    _with_trials(db)
    full = _objects(db)
    with sqlite3.connect(db) as conn:  # what a kill between CREATE TABLE and CREATE INDEX left
        conn.execute("DROP INDEX ix_studies_study_name")
        conn.execute("DROP INDEX ix_trials_study_id")
    assert ("index", "ix_studies_study_name") not in _objects(db)
    storage = open_storage(f"sqlite:///{db}")
    assert _objects(db) == full
    assert len(optuna.load_study(study_name="s", storage=storage).trials) == 3
    with storage.engine.connect() as conn:
        assert missing_schema(conn) == ([], [])


def test_a_schema_missing_tables_is_completed(tmp_path: Path) -> None:
    db = tmp_path / "study.db"
    _with_trials(db, 2)
    full = _objects(db)
    with sqlite3.connect(db) as conn:
        conn.execute("DROP TABLE trial_intermediate_values")
        conn.execute("DROP TABLE study_system_attributes")
    open_storage(f"sqlite:///{db}")
    assert _objects(db) == full
    assert count_complete(db, "s") == 2


def test_a_repair_that_cannot_succeed_changes_nothing_and_says_what_to_do(tmp_path: Path) -> None:
    db = tmp_path / "study.db"
    _with_trials(db)
    with sqlite3.connect(db) as conn:  # no unique index, and a duplicate study name since
        conn.execute("DROP INDEX ix_studies_study_name")
        conn.execute("INSERT INTO studies (study_name) VALUES ('s')")
    before = db.read_bytes() if not (tmp_path / "study.db-wal").exists() else None
    with pytest.raises(StorageError) as info:
        open_storage(f"sqlite:///{db}")
    text = str(info.value)
    assert "ix_studies_study_name" in text and "no trial is lost" in text
    assert "back the database up" in text and "\n" not in text
    assert count_complete(db, "s") == 3
    if before is not None:
        assert db.read_bytes() == before


def test_a_killed_schema_creation_leaves_all_or_nothing(tmp_path: Path) -> None:
    """SIGKILL after each CREATE statement of a new storage: the file holds no table or every
    table with every index (or optuna's own version stamp is what is left to add); opening it
    again completes it."""
    code = (
        "import os, signal, sys, sqlalchemy\n"
        "from sqlalchemy import event\n"
        "from ehstune.tune.storage import open_storage\n"
        "n, seen = int(sys.argv[2]), [0]\n"
        "@event.listens_for(sqlalchemy.engine.Engine, 'after_cursor_execute')\n"
        "def _kill(conn, cursor, statement, *a):\n"
        "    if statement.lstrip().upper().startswith('CREATE'):\n"
        "        seen[0] += 1\n"
        "        if seen[0] == n: os.kill(os.getpid(), signal.SIGKILL)\n"
        "open_storage(sys.argv[1])\n"
        "print(seen[0])\n"
    )
    probe = subprocess.run(
        [sys.executable, "-c", code, f"sqlite:///{tmp_path / 'probe.db'}", "0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert probe.returncode == 0, probe.stderr
    creates, full = int(probe.stdout), _objects(tmp_path / "probe.db")
    optuna_tables = {o for o in full if o[1] != "alembic_version"}
    for n in range(1, creates + 1):
        db = tmp_path / f"k{n}.db"
        p = subprocess.run(
            [sys.executable, "-c", code, f"sqlite:///{db}", str(n)],
            capture_output=True,
            timeout=120,
        )
        assert p.returncode == -9, (n, p.stderr)
        left = _objects(db)
        assert left in (set(), optuna_tables, full), (n, sorted(optuna_tables - left))
        open_storage(f"sqlite:///{db}")
        assert _objects(db) == full, n


def test_custom_sqlite_targets_are_checked_before_anything_is_made(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study = write_study(tmp_path, trials=2)
    elsewhere = tmp_path / "elsewhere"
    d = tmp_path / "db"
    d.mkdir()
    (d / "x.db.lock").symlink_to(elsewhere / "lock")  # a dangling link as the lock file
    (d / "y.db").symlink_to(elsewhere / "y")  # and as the database
    (d / "folder.db").mkdir()
    (d / "text.db").write_text("not a database\n")
    cases = {
        "x.db": "symbolic link",
        "y.db": "symbolic link",
        "folder.db": "not a regular file",
        "text.db": "not a SQLite database",
        "missing/z.db": "no such directory",
    }
    for name, why in cases.items():
        url = f"sqlite:///{d / name}"
        code = main(["tune", str(study), "--storage", url, "--results", str(tmp_path / "r")])
        err = capsys.readouterr().err.strip()
        assert code == 2 and why in err and len(err.splitlines()) == 1, (name, err)
    assert not elsewhere.exists()  # nothing created through a link
    assert sorted(p.name for p in d.iterdir()) == ["folder.db", "text.db", "x.db.lock", "y.db"]
    assert (d / "text.db").read_text() == "not a database\n"


def test_reading_commands_create_no_storage_lock_or_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "folder.db").mkdir()
    (tmp_path / "text.db").write_text("hello")
    (tmp_path / "empty.db").write_bytes(b"")
    sqlite3.connect(tmp_path / "other.db").execute("CREATE TABLE t (x)").connection.close()
    before = {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()}
    cases = {
        "typo.db": "no such SQLite database",
        "folder.db": "no such SQLite database",
        "text.db": "not a SQLite database",
        "empty.db": "not a SQLite database",
        "other.db": "not a complete optuna storage",
    }
    for name, why in cases.items():
        url = f"sqlite:///{tmp_path / name}"
        assert main(["dashboard", "--storage", url, "--port", "0"]) == 2, name
        err = capsys.readouterr().err.strip()
        assert why in err and len(err.splitlines()) == 1, (name, err)
    after = {p.name: p.stat().st_mtime_ns for p in tmp_path.iterdir()}
    assert after == before  # no typo.db, no *.lock, no table added to other.db
    with pytest.raises(ConfigError, match="no such SQLite"):
        open_storage(f"sqlite:///{tmp_path / 'typo.db'}", create=False)


_HOLD = (  # holds the lock until the file argv[2] exists (at most 120 s)
    "import os, sys, time\n"
    "from ehstune.tune.sqlitelock import sqlite_lock\n"
    "with sqlite_lock(sys.argv[1], 'holding it for the test'):\n"
    "    print('held', flush=True)\n"
    "    t0 = time.monotonic()\n"
    "    while not os.path.exists(sys.argv[2]) and time.monotonic() - t0 < 120:\n"
    "        time.sleep(0.05)\n"
)


def _holder(db: Path, release: Path) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLD, str(db), str(release)], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None and proc.stdout.readline() == "held\n"
    return proc


def test_a_held_lock_is_reported_with_its_holder_and_times_out(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = tmp_path / "study.db"
    holder = _holder(db, tmp_path / "release")
    try:
        monkeypatch.setattr(sqlitelock, "LOCK_NOTE_S", 0.2)
        notes: list[str] = []
        t0 = time.monotonic()
        with pytest.raises(StorageError) as info:
            with sqlitelock.sqlite_lock(str(db), "test", timeout_s=1.0, note=notes.append):
                pass
        assert 1.0 <= time.monotonic() - t0 < 10
        who = f"pid {holder.pid} on {os.uname().nodename}, holding it for the test since"
        assert len(notes) == 1 and who in notes[0] and "study.db.lock" in notes[0]
        assert who in str(info.value) and "kill -CONT" in str(info.value)
    finally:
        holder.kill()
        holder.wait()
    with sqlitelock.sqlite_lock(str(db), "after"):  # a dead holder's flock is gone
        assert "after since" in (tmp_path / "study.db.lock").read_text()


def test_tune_waits_for_a_held_lock_and_says_who_holds_it(tmp_path: Path) -> None:
    study = write_study(tmp_path, trials=2, population=2, duration=0.1)
    db = tmp_path / "r" / "rel" / "study.db"
    db.parent.mkdir(parents=True)
    holder = _holder(db, tmp_path / "release")
    tune = subprocess.Popen(
        cli("tune", str(study), "--results", str(tmp_path / "r"), "--quiet"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert tune.stderr is not None
        line = tune.stderr.readline()  # the tune waits, and says for whom
        (tmp_path / "release").touch()
        assert tune.wait(timeout=600) == 0, line + tune.stderr.read()
    finally:
        (tmp_path / "release").touch()
        holder.wait()
        if tune.poll() is None:
            tune.kill()
            tune.wait()
    assert f"held by pid {holder.pid} on " in line and "holding it for the test" in line, line
    assert count_complete(db, "rel/bsmc") == 2


def test_one_line_is_one_function() -> None:
    """``errors.one_line`` escapes line breaks in a text; the database-error helper of
    ``tune.schema`` (an exception → its driver's message on one line) had the same name."""
    import ast

    import sqlalchemy.exc

    from ehstune.tune import schema

    root = Path(schema.__file__).parents[1]
    defs = [
        str(p.relative_to(root))
        for p in sorted(root.rglob("*.py"))
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8")))
        if isinstance(node, ast.FunctionDef) and node.name == "one_line"
    ]
    assert defs == ["errors.py"]
    err = sqlalchemy.exc.OperationalError("SELECT 1", {}, Exception("disk I/O\nerror"))
    assert schema.error_line(err) == "disk I/O error"


def test_a_dropped_server_connection_is_replaced_after_a_pause(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Without ``pool_pre_ping`` a pooled connection that sat idle is pinged before it is
    used again: one the server dropped meanwhile (a restart, an idle timeout) is replaced
    instead of failing the next statement."""
    import sqlalchemy

    from ehstune.tune import storage as st

    url = os.environ.get("EHSTUNE_TEST_PG_URL")
    if not url:
        pytest.skip("EHSTUNE_TEST_PG_URL is not set (.ci/run sets it to the local PostgreSQL)")
    storage = open_storage(url)
    with storage.engine.connect() as conn:  # the pooled connection, then dropped by the server
        pid = conn.execute(sqlalchemy.text("SELECT pg_backend_pid()")).scalar_one()
    killer = sqlalchemy.create_engine(url, poolclass=sqlalchemy.pool.NullPool)
    with killer.connect() as conn:
        assert conn.execute(sqlalchemy.text(f"SELECT pg_terminate_backend({pid})")).scalar_one()
    killer.dispose()
    monkeypatch.setattr(st, "IDLE_PING_S", -1.0)  # every pooled connection counts as idle
    with storage.engine.connect() as conn:
        new = conn.execute(sqlalchemy.text("SELECT pg_backend_pid()")).scalar_one()
    assert new != pid
    storage.get_all_studies()  # optuna's own reads work on the replaced connection
    storage.engine.dispose()
