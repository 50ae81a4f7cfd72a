"""Files in results and export directories: atomic, never through a symlink, nothing lost.

Covers :mod:`ehstune.fileio`, the writers that use it (results, report, limit, sensitivity,
worst) and the rules of ``export --force`` (:mod:`ehstune.deploy.manifest`).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ehstune.analysis.limit import LimitGrid, LimitResult, write_limit
from ehstune.cli import main
from ehstune.deploy.exportdir import CONTENT_FILES, EXPORT_FILES, export_from_gains
from ehstune.deploy.manifest import MANIFEST_FILE, file_digest
from ehstune.fileio import FileWriteError, atomic_files, atomic_path, atomic_write_text
from ehstune.study import parse_study
from ehstune.tune.results import load_results, write_results
from tests.synthetic_results import make_results_dir

SMALL: dict[str, Any] = {
    "study": {"name": "fsafe", "seed": 1, "controllers": ["bsmc", "stabc"]},
    "simulation": {"duration": 0.3, "t_skip": 0.05},
    "uncertainty": {
        "scenarios": 0,
        "fixed": [
            {"leakage_scale": 1.0, "friction": 20.0, "delta_f_before": 0.2, "delta_f_after": 0.2},
            {"leakage_scale": 0.5, "friction": 0.0, "delta_f_before": -0.3, "delta_f_after": 0.1},
        ],
    },
}
GAINS = {"c": 200.0, "k1": 200.0, "eta1": 80.0, "eta2": 2e5, "eta3": 2e7, "lambda": 1.5}
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]), *sys.path])}


def _snapshot(d: Path) -> dict[str, bytes]:
    """Every entry of ``d`` (recursively, links as their target text) → its bytes."""
    out = {}
    for p in sorted(d.rglob("*")):
        key = str(p.relative_to(d))
        out[key] = (
            os.readlink(p).encode()
            if p.is_symlink()
            else (p.read_bytes() if p.is_file() else b"<dir>")
        )
    return out


def _one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err and "error:" in err, err
    return err


@pytest.fixture(scope="module")
def base_results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path, _ = make_results_dir(tmp_path_factory.mktemp("res") / "fsafe", SMALL)
    return path


@pytest.fixture
def results(base_results: Path, tmp_path: Path) -> Path:
    d = tmp_path / "results" / "fsafe"
    shutil.copytree(base_results, d)
    return d


@pytest.fixture(scope="module")
def base_export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("exp")
    (tmp / "g.json").write_text(json.dumps(GAINS))
    export_from_gains(tmp / "g.json", "stabc", tmp / "export", study=parse_study(SMALL))
    return tmp / "export"


# --- ehstune.fileio --------------------------------------------------------------------------


def test_atomic_write_replaces_and_leaves_no_temporary(tmp_path: Path) -> None:
    p = tmp_path / "a.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two" and [x.name for x in tmp_path.iterdir()] == ["a.txt"]


def test_symlinked_target_or_directory_is_refused(tmp_path: Path) -> None:
    outside = tmp_path / "outside.txt"
    outside.write_text("precious")
    d = tmp_path / "d"
    d.mkdir()
    (d / "link.txt").symlink_to(outside)
    with pytest.raises(FileWriteError, match="symbolic link"):
        atomic_write_text(d / "link.txt", "x")
    (tmp_path / "linked_dir").symlink_to(d)
    with pytest.raises(FileWriteError, match="symbolically linked directory"):
        atomic_write_text(tmp_path / "linked_dir" / "new.txt", "x")
    assert outside.read_text() == "precious" and (d / "link.txt").is_symlink()
    assert sorted(x.name for x in d.iterdir()) == ["link.txt"]


def test_failed_writer_keeps_the_previous_file(tmp_path: Path) -> None:
    p = tmp_path / "f.csv"
    p.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".csv"
        tmp.write_text("half")
        raise RuntimeError("writer failed")
    assert p.read_text() == "old" and [x.name for x in tmp_path.iterdir()] == ["f.csv"]


def test_atomic_files_is_all_or_nothing(tmp_path: Path) -> None:
    d = tmp_path / "out"
    d.mkdir()
    (d / "a").write_text("A")
    with pytest.raises(RuntimeError), atomic_files(d) as stage:
        stage.write_text("a", "new A")
        stage.write_text("b", "new B")
        raise RuntimeError("stop")
    assert _snapshot(d) == {"a": b"A"}
    new = tmp_path / "new"
    with pytest.raises(RuntimeError), atomic_files(new) as stage:
        stage.write_text("a", "x")
        raise RuntimeError("stop")
    assert not new.exists()  # created for the write, removed with it
    with atomic_files(d) as stage:
        stage.write_text("a", "new A")
        stage.write_text("b", "new B")
    assert _snapshot(d) == {"a": b"new A", "b": b"new B"}


# --- disk full: RLIMIT_FSIZE makes every large write fail with EFBIG, even as root ------------

_LIMITED = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
{body}
"""


def _run_limited(body: str, limit: int) -> subprocess.CompletedProcess[str]:
    code = _LIMITED.format(limit=limit, body=body)
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=300
    )


def test_disk_full_report_keeps_the_previous_report(results: Path) -> None:
    assert main(["report", str(results)]) == 0
    before = _snapshot(results)
    assert "fronts.png" in before and "report.html" in before
    body = f"from ehstune.cli import main\nsys.exit(main(['report', {str(results)!r}]))"
    out = _run_limited(body, 4096)  # the PNG figures are larger
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert "cannot write" in out.stderr
    assert _snapshot(results) == before  # every file as it was, no staging leftovers


def test_disk_full_results_keep_the_previous_files(results: Path) -> None:
    before = _snapshot(results)
    body = (
        "from ehstune.tune.results import load_results, write_results\n"
        f"r = load_results({str(results)!r})\n"
        "import pandas as pd\n"
        "big = pd.concat([r.trials] * 200, ignore_index=True)\n"
        "from ehstune.errors import EhstuneError\n"
        "try:\n"
        "    write_results(r.path, r.study, big, r.scenarios, r.meta)\n"
        "except EhstuneError as e:\n"
        "    print(e, file=sys.stderr); sys.exit(2)\n"
    )
    out = _run_limited(body, 16384)
    assert out.returncode == 2, out.stderr
    assert "cannot write" in out.stderr
    assert _snapshot(results) == before


# --- no write through a symlink in a results directory (refused, the target unchanged) -------


@pytest.mark.parametrize("name", ["report.md", "report.html", "fronts.png", "fronts.csv"])
def test_report_refuses_symlinks(
    results: Path, tmp_path: Path, name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    outside = tmp_path / "outside"
    outside.write_text("precious")
    (results / name).symlink_to(outside)
    before = _snapshot(results)
    assert main(["report", str(results)]) == 2
    assert "symbolic link" in _one_line_error(capsys)
    assert outside.read_text() == "precious"
    assert _snapshot(results) == before  # nothing else was written either


def test_results_never_write_through_a_planted_temporary_link(
    results: Path, tmp_path: Path
) -> None:
    outside = tmp_path / "outside"
    outside.write_text("precious")
    (results / ".trials.csv.tmp").symlink_to(outside)  # the old fixed temporary name
    r = load_results(results)
    write_results(results, r.study, r.trials, r.scenarios, r.meta)
    assert outside.read_text() == "precious"
    assert not (results / "trials.csv").is_symlink() and (results / "trials.csv").is_file()
    (results / "trials.csv").unlink()
    (results / "trials.csv").symlink_to(outside)
    with pytest.raises(FileWriteError, match="symbolic link"):
        write_results(results, r.study, r.trials, r.scenarios, r.meta)
    assert outside.read_text() == "precious"


def test_results_directory_that_is_a_symlink_is_refused(results: Path, tmp_path: Path) -> None:
    link = tmp_path / "link"
    link.symlink_to(results)
    r = load_results(link)
    with pytest.raises(FileWriteError, match="symbolically linked directory"):
        write_results(link, r.study, r.trials, r.scenarios, r.meta)


@pytest.mark.parametrize(
    ("command", "name"),
    [
        (["sensitivity", "--controller", "stabc", "-n", "8"], "sensitivity_stabc.csv"),
        (
            ["worst", "--controller", "stabc", "--popsize", "1", "--maxiter", "1"],
            "worst_stabc.json",
        ),
    ],
    ids=["sensitivity", "worst"],
)
def test_analysis_files_refuse_symlinks(
    results: Path, tmp_path: Path, command: list[str], name: str, capsys: Any
) -> None:
    outside = tmp_path / "outside"
    outside.write_text("precious")
    (results / name).symlink_to(outside)
    assert main([command[0], str(results), *command[1:]]) == 2
    assert "symbolic link" in _one_line_error(capsys)
    assert outside.read_text() == "precious" and (results / name).is_symlink()
    (results / name).unlink()
    assert main([command[0], str(results), *command[1:]]) == 0  # and without the link: written
    assert (results / name).is_file()


def _limit_result() -> LimitResult:
    t = np.linspace(0.0, 0.01, 11)
    return LimitResult(
        rms_error_deg=0.01, status="Solve_Succeeded", success=True, iterations=3, solve_s=0.1,
        build_s=0.1, grid=LimitGrid(), horizon=(0.0, 0.01), window=(0.0, 0.01),
        scenario={"friction": 0.0}, scenario_index=0, t=t, theta=np.zeros(11), u=np.zeros(10),
    )  # fmt: skip


def test_limit_json_is_written_by_the_library_and_refuses_symlinks(
    results: Path, tmp_path: Path
) -> None:
    p = write_limit(results, _limit_result(), "fsafe")
    assert p == results / "limit.json"
    data = json.loads(p.read_text())
    assert data["study"] == "fsafe" and data["rms_error_deg"] == 0.01
    outside = tmp_path / "outside"
    outside.write_text("precious")
    p.unlink()
    p.symlink_to(outside)
    with pytest.raises(FileWriteError, match="symbolic link"):
        write_limit(results, _limit_result(), "fsafe")
    assert outside.read_text() == "precious"


# --- export --force and the output path --------------------------------------------------------


def _export(capsys: Any, out: str, *extra: str, source: Path) -> tuple[int, str]:
    rc = main(["export", "--gains", str(source / "gains.json"), "--controller", "stabc",
               "--out", out, *extra])  # fmt: skip
    cap = capsys.readouterr()
    return rc, cap.err.strip()


def test_every_export_has_a_manifest_of_its_files(base_export: Path) -> None:
    assert sorted(p.name for p in base_export.iterdir()) == sorted(EXPORT_FILES)
    man = json.loads((base_export / MANIFEST_FILE).read_text())
    assert man["format"] == "ehstune-export" and man["manifest_version"] == 1
    assert man["files"] == {n: file_digest(base_export / n) for n in CONTENT_FILES}


@pytest.mark.parametrize("out", [".", "..", "../.."])
def test_out_that_is_the_cwd_or_an_ancestor_is_refused(
    base_export: Path, tmp_path: Path, out: str, capsys: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    (work / "notes.txt").write_text("mine")
    monkeypatch.chdir(work)
    before = _snapshot(tmp_path)
    for extra in ((), ("--force",)):
        rc, err = _export(capsys, out, *extra, source=base_export)
        assert rc == 2 and "\n" not in err and "current directory" in err, err
    assert _snapshot(tmp_path) == before


def test_out_or_results_that_is_a_file_is_refused(
    base_export: Path, results: Path, tmp_path: Path, capsys: Any
) -> None:
    f = tmp_path / "file.txt"
    f.write_text("mine")
    for extra in ((), ("--force",)):
        rc, err = _export(capsys, str(f), *extra, source=base_export)
        assert rc == 2 and "\n" not in err, err
    assert f.read_text() == "mine"
    assert main(["export", str(f), "--controller", "stabc", "--out", str(tmp_path / "o")]) == 2
    assert "not a results directory" in _one_line_error(capsys)
    assert not (tmp_path / "o").exists()


def test_force_never_replaces_a_results_directory_or_its_parent(results: Path, capsys: Any) -> None:
    before = _snapshot(results.parent)
    for out in (results, results.parent):
        rc = main(["export", str(results), "--controller", "stabc", "--pick", "trial:0",
                   "--out", str(out), "--force"])  # fmt: skip
        assert rc == 2
        err = _one_line_error(capsys)  # the results directory itself is refused up front
        assert ("input" in err) if out != results else ("is a results directory" in err), err
    assert _snapshot(results.parent) == before


def test_force_refuses_a_results_directory_given_as_other_output(
    results: Path, base_export: Path, capsys: Any
) -> None:
    before = _snapshot(results)
    rc, err = _export(capsys, str(results), "--force", source=base_export)
    assert rc == 2 and "results directory" in err
    assert _snapshot(results) == before


def test_force_replaces_exports_old_and_new_but_nothing_else(
    base_export: Path, tmp_path: Path, capsys: Any
) -> None:
    out = tmp_path / "e"
    shutil.copytree(base_export, out)
    (out / "gains.json").write_text((out / "gains.json").read_text())  # same content
    assert _export(capsys, str(out), "--force", source=base_export)[0] == 0
    (out / MANIFEST_FILE).unlink()  # an export from before manifests: gains.json + code
    (out / "scenarios.parquet").unlink()
    assert _export(capsys, str(out), "--force", source=base_export)[0] == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(EXPORT_FILES)
    (out / MANIFEST_FILE).unlink()
    (out / "README.txt").write_text("my notes")  # a legacy export plus a file of the user's
    rc, err = _export(capsys, str(out), "--force", source=base_export)
    assert rc == 2 and "not an ehstune export" in err and "README.txt" in err
    assert (out / "README.txt").read_text() == "my notes"
    (out / "README.txt").unlink()
    manifest = json.loads((base_export / MANIFEST_FILE).read_text())
    manifest["files"]["README.txt"] = "0" * 64  # a manifest cannot vouch for other files
    (out / MANIFEST_FILE).write_text(json.dumps(manifest))
    (out / "README.txt").write_text("my notes")
    rc, err = _export(capsys, str(out), "--force", source=base_export)
    assert rc == 2 and (out / "README.txt").read_text() == "my notes"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e"]  # no temporary leftovers


def test_force_refuses_symlinks_and_subdirectories(
    base_export: Path, tmp_path: Path, capsys: Any
) -> None:
    real = tmp_path / "real"
    shutil.copytree(base_export, real)
    (tmp_path / "link").symlink_to(real)
    rc, err = _export(capsys, str(tmp_path / "link"), "--force", source=base_export)
    assert rc == 2 and "symbolic link" in err
    (real / "sub").mkdir()
    rc, err = _export(capsys, str(real), "--force", source=base_export)
    assert rc == 2 and "not a regular file" in err
    assert (real / "sub").is_dir() and (tmp_path / "link").is_symlink()


def test_export_never_replaces_its_own_source(
    base_export: Path, tmp_path: Path, capsys: Any
) -> None:
    src = tmp_path / "src"
    shutil.copytree(base_export, src)
    before = _snapshot(src)
    rc, err = _export(capsys, str(src), "--force", source=src)
    assert rc == 2 and "input" in err
    assert _snapshot(src) == before


def test_build_dir_that_is_a_file_is_refused(
    base_export: Path, tmp_path: Path, capsys: Any
) -> None:
    f = tmp_path / "build"
    f.write_text("mine")
    assert main(["verify", str(base_export), "--build-dir", str(f)]) == 2
    assert "--build-dir" in _one_line_error(capsys)
    assert f.read_text() == "mine"


def test_manifest_is_written_atomically_too(base_export: Path, tmp_path: Path) -> None:
    """The export directory as a whole: a failed export leaves no directory and no temp."""
    out = tmp_path / "e"
    body = (
        "from ehstune.cli import main\n"
        f"sys.exit(main(['export', '--gains', {str(base_export / 'gains.json')!r}, "
        f"'--controller', 'stabc', '--out', {str(out)!r}]))"
    )
    res = _run_limited(body, 2048)  # scenarios.parquet and the C files are larger
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", ["study.db", "study.db.lock"])
def test_tune_refuses_a_symlinked_sqlite_file(tmp_path: Path, name: str, capsys: Any) -> None:
    toml = tmp_path / "s.toml"
    toml.write_text('[study]\nname = "linked"\ntrials = 2\n[simulation]\nduration = 0.2\n')
    d = tmp_path / "results" / "linked"
    d.mkdir(parents=True)
    outside = tmp_path / "outside" / name  # SQLite or the lock would create it through the link
    outside.parent.mkdir()
    (d / name).symlink_to(outside)
    assert main(["tune", str(toml), "--results", str(tmp_path / "results")]) == 2
    assert "symbolic link" in _one_line_error(capsys)
    assert not outside.exists() and sorted(p.name for p in d.iterdir()) == [name]


def test_leftovers_of_a_killed_write_are_swept_once_stale(tmp_path: Path) -> None:
    """A SIGKILLed writer's temporary file and staging directory are removed by the next write
    into the directory once older than STALE_AFTER_S; fresh ones (a writer in progress), other
    files and symlinks are left alone."""
    import os
    import time

    from ehstune.fileio import STALE_AFTER_S, atomic_files, atomic_write_text

    old = time.time() - STALE_AFTER_S - 10
    stale_tmp = tmp_path / ".trials.parquet.0a1b2c3d.tmp.parquet"
    fresh_tmp = tmp_path / ".summary.json.deadbeef.tmp.json"
    stale_stage = tmp_path / ".ehstune-staging-abc123"
    user_file = tmp_path / ".notes.0a1b2c3d.txt"  # not our pattern
    for f in (stale_tmp, fresh_tmp, user_file):
        f.write_text("x")
    stale_stage.mkdir()
    (stale_stage / "report.html").write_text("partial")
    link = tmp_path / ".x.01234567.tmp"
    link.symlink_to(user_file)
    for p in (stale_tmp, stale_stage, user_file):
        os.utime(p, (old, old))
    os.utime(link, (old, old), follow_symlinks=False)

    atomic_write_text(tmp_path / "a.txt", "new")
    assert not stale_tmp.exists() and not stale_stage.exists()
    assert fresh_tmp.exists() and user_file.exists() and link.is_symlink()

    stale_tmp.write_text("x")
    os.utime(stale_tmp, (old, old))
    with atomic_files(tmp_path) as stage:
        stage.write_text("b.txt", "b")
    assert not stale_tmp.exists() and (tmp_path / "b.txt").read_text() == "b"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [".summary.json.deadbeef.tmp.json", ".notes.0a1b2c3d.txt", ".x.01234567.tmp", "a.txt",
         "b.txt"]
    )  # fmt: skip
