"""Secrets (issue 19, item 1): a storage URL's password never reaches a file, a report, a log
line, stdout/stderr or an error message.

The local PostgreSQL trusts 127.0.0.1, so any password connects: the tests put a unique one in
the URL, run ``tune`` (tiny study), ``report``, ``export`` and the dashboard on the results
directory (its redacted URL must still open the storage), and grep every file they write and
everything they print for it. Unparsable URLs and unreachable servers must not echo it either.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import optuna
import pytest
from sqlalchemy.engine import make_url

from ehstune.credentials import MASK, connect_url, hide_secrets, is_redacted, redact_url

PASSWORD = f"s3cretPW{uuid.uuid4().hex[:12]}"
TIMEOUT_S = 600

TINY = """
[study]
name = "{name}"
seed = 5
trials = 6
population = 3
controllers = ["bsmc"]
{storage}

[simulation]
duration = 0.1
t_skip = 0.02

[uncertainty]
scenarios = 2
delta_f = [-0.3, 0.3]
"""


def _pg_url() -> str:
    url = os.environ.get("EHSTUNE_TEST_PG_URL")
    if not url:
        pytest.skip("EHSTUNE_TEST_PG_URL is not set (.ci/run sets it to the local PostgreSQL)")
    return url


def _with_password(url: str, password: str = PASSWORD) -> str:
    return make_url(url).set(password=password).render_as_string(hide_password=False)


def _run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ehstune", *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        env={**os.environ, **(env or {})},
    )


def _leaks(root: Path, skip: tuple[Path, ...] = ()) -> list[str]:
    """Every file under ``root`` whose bytes hold the password (raw or URL-quoted)."""
    needles = (PASSWORD.encode(), PASSWORD.encode("utf-16-le"))
    out = []
    for p in sorted(root.rglob("*")):
        if p.is_file() and not p.is_symlink() and p not in skip:
            data = p.read_bytes()
            if any(n in data for n in needles):
                out.append(str(p.relative_to(root)))
    return out


def _printed(*procs: subprocess.CompletedProcess[str]) -> list[str]:
    return [
        f"{p.args[3]}: {stream}"
        for p in procs
        for stream, text in (("stdout", p.stdout), ("stderr", p.stderr))
        if PASSWORD in text
    ]


def _drop(url: str, name: str) -> None:
    for s in optuna.get_all_study_names(storage=url):
        if s.startswith(f"{name}/") or s.startswith(f"{name}-ideal/"):
            optuna.delete_study(study_name=s, storage=url)


def _dashboard_opens(results: Path, tmp: Path) -> tuple[bool, str]:
    """Start ``ehstune dashboard RESULTS_DIR`` on a free port; (it listened, all it printed)."""
    log = tmp / "dashboard.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "ehstune", "dashboard", str(results), "--port", "0"],
            stdout=fh,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            deadline = time.monotonic() + 300  # a loaded machine imports slowly
            while time.monotonic() < deadline:
                if "optuna-dashboard on http" in log.read_text() or proc.poll() is not None:
                    break
                time.sleep(0.1)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    text = log.read_text()
    log.unlink()
    return "optuna-dashboard on http" in text, text


@pytest.mark.slow
def test_tune_report_export_never_store_or_print_the_password(tmp_path: Path) -> None:
    base = _pg_url()
    url = _with_password(base)
    name = f"secret_{uuid.uuid4().hex[:8]}"
    study = tmp_path / "study.toml"
    study.write_text(TINY.format(name=name, storage=""))
    res = tmp_path / "res"
    try:
        tune = _run("tune", str(study), "--storage", url, "--results", str(res))
        assert tune.returncode == 0, tune.stderr
        again = _run("tune", str(study), "--storage", url, "--results", str(res), "--trials", "9")
        assert again.returncode == 0, again.stderr
        report = _run("report", str(res / name), "--no-worst")
        assert report.returncode == 0, report.stderr
        export = _run(
            "export", str(res / name), "--controller", "bsmc", "--out", str(tmp_path / "exp")
        )
        assert export.returncode == 0, export.stderr
        listened, dash = _dashboard_opens(res / name, tmp_path)
        assert listened, dash  # the redacted URL of study.json opens the storage
        assert PASSWORD not in dash
        assert _printed(tune, again, report, export) == []
        assert _leaks(tmp_path) == []
        meta = (res / name / "study.json").read_text()
        assert f":{MASK}@" in meta  # the URL is recorded, its password masked
        assert f":{MASK}@" in tune.stdout
    finally:
        _drop(base, name)


@pytest.mark.slow
def test_password_in_the_study_file_is_not_copied(tmp_path: Path) -> None:
    base = _pg_url()
    name = f"secret_{uuid.uuid4().hex[:8]}"
    study = tmp_path / "study.toml"
    study.write_text(TINY.format(name=name, storage=f'storage = "{_with_password(base)}"'))
    try:
        tune = _run("tune", str(study), "--results", str(tmp_path / "res"))
        assert tune.returncode == 0, tune.stderr
        assert _printed(tune) == []
        assert _leaks(tmp_path, skip=(study,)) == []  # the user's own file holds it, nothing else
    finally:
        _drop(base, name)


@pytest.mark.parametrize(
    "url",
    [
        # nothing listens on port 1: the driver's error must not carry the password
        f"postgresql+psycopg2://postgres:{PASSWORD}@127.0.0.1:1/test",
        f"postgresql+psycopg2://postgres:{PASSWORD}@127.0.0.1:notaport/test",  # unparsable
        f"nosuchdb://postgres:{PASSWORD}@127.0.0.1/test",  # unknown dialect
        f"postgresql+psycopg2://postgres@127.0.0.1:1/test?password={PASSWORD}",
        f"sqlite:///{{tmp}}/missing/dir/x.db?password={PASSWORD}",
        f"redis://:{PASSWORD}@127.0.0.1:1/0",  # a journal storage on Redis
        f"rediss://user:{PASSWORD}@127.0.0.1:1/0?prefix=x",
    ],
    # fixed ids: the password is random per process, and pytest-xdist workers must collect
    # the same test names
    ids=[
        "port-refused",
        "port-unparsable",
        "unknown-dialect",
        "query-password",
        "sqlite-query",
        "redis",
        "rediss-prefix",
    ],
)
def test_errors_never_echo_the_password(url: str, tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_text(TINY.format(name="secret_err", storage=""))
    url = url.replace("{tmp}", str(tmp_path))
    for args in (
        ("tune", str(study), "--storage", url, "--results", str(tmp_path / "res")),
        ("dashboard", "--storage", url, "--port", "0"),
    ):
        p = _run(*args)
        assert p.returncode == 2, (p.stdout, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert "Traceback" not in p.stderr
        assert _printed(p) == []
    assert _leaks(tmp_path, skip=(study,)) == []


@pytest.mark.slow
def test_redis_password_is_never_stored_or_printed(tmp_path: Path) -> None:
    """The same for a journal storage on Redis: its password is masked in ``study.json`` and
    every line, and the masked URL still opens the storage (the local Redis has no password,
    so the client connects without one)."""
    import redis

    try:
        redis.Redis.from_url("redis://127.0.0.1:6379/0", socket_connect_timeout=2).ping()
    except redis.exceptions.RedisError:
        pytest.skip("no Redis server answers on 127.0.0.1:6379")
    prefix = f"ehstune-secret-{uuid.uuid4().hex[:12]}"
    url = f"redis://:{PASSWORD}@127.0.0.1:6379/0?prefix={prefix}"
    name = f"secret_{uuid.uuid4().hex[:8]}"
    study = tmp_path / "study.toml"
    study.write_text(TINY.format(name=name, storage=""))
    res = tmp_path / "res"
    try:
        tune = _run("tune", str(study), "--storage", url, "--results", str(res))
        assert tune.returncode == 0, tune.stderr
        listened, dash = _dashboard_opens(res / name, tmp_path)
        assert listened, dash  # the masked URL of study.json opens the storage
        assert PASSWORD not in dash
        assert _printed(tune) == []
        assert _leaks(tmp_path) == []
        meta = json.loads((res / name / "study.json").read_text())
        assert meta["storage"] == f"redis://:{MASK}@127.0.0.1:6379/0?prefix={prefix}"
    finally:
        r = redis.Redis.from_url("redis://127.0.0.1:6379/0")
        keys = list(r.scan_iter(f"{prefix}:*"))
        if keys:
            r.delete(*keys)


def test_redacted_urls_connect_without_their_password() -> None:
    url = f"postgresql+psycopg2://postgres:{PASSWORD}@127.0.0.1:5432/test"
    shown = redact_url(url)
    assert shown == "postgresql+psycopg2://postgres:***@127.0.0.1:5432/test"
    assert is_redacted(shown) and not is_redacted(url)
    # libpq then reads PGPASSWORD or ~/.pgpass
    assert connect_url(shown) == "postgresql+psycopg2://postgres@127.0.0.1:5432/test"
    assert connect_url(url) == url  # a real password is used as given
    q = redact_url(f"mysql+pymysql://root@h/db?charset=utf8&password={PASSWORD}")
    assert PASSWORD not in q and is_redacted(q)
    assert connect_url(q) == "mysql+pymysql://root@h/db?charset=utf8"
    assert redact_url("sqlite:///results/x/study.db") == "sqlite:///results/x/study.db"
    quoted = f"postgresql://u:{PASSWORD}%40x@h/db"
    assert PASSWORD not in redact_url(quoted)
    msg = f"Could not parse SQLAlchemy URL from string 'postgresql://u:{PASSWORD}@h:x/db'"
    assert PASSWORD not in hide_secrets(msg, f"postgresql://u:{PASSWORD}@h:x/db")


def test_redacted_url_that_cannot_connect_says_where_the_password_comes_from(
    tmp_path: Path,
) -> None:
    base = _pg_url()
    # a user the server does not know: the masked password cannot help, the message says why
    shown = make_url(base).set(username="nobody_" + uuid.uuid4().hex[:6], password=MASK)
    results = tmp_path / "res"
    results.mkdir()
    text = json.dumps({"config": {}, "storage": shown.render_as_string(hide_password=False)})
    (results / "study.json").write_text(text)
    p = _run("dashboard", str(results), "--port", "0", env={"PGPASSWORD": ""})
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert "PGPASSWORD or ~/.pgpass" in p.stderr
