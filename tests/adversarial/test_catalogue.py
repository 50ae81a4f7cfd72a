"""The adversarial catalogue over every command: exit 2 with one line for bad input, exit 1 for
a failed verification, never a traceback or a hang, nothing written outside the target and
nothing lost in an existing results or export directory (see :mod:`harness`)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from ehstune.controllers import names as controller_names

from .cases import (
    GAINS,
    GAINS_COMMANDS,
    RESULTS,
    RESULTS_COMMANDS,
    STUDIES,
    STUDY_COMMANDS,
    Case,
    garbage,
    put,
)
from .harness import Tally, run_case

R = "results/adv"
E = "export/stabc"


def _study_cases() -> list[Case]:
    return [
        Case(f"study-{k}-{c}", lambda ws, k=k, c=c: STUDY_COMMANDS[c](STUDIES[k](ws)))
        for k in STUDIES
        for c in STUDY_COMMANDS
    ]


def _gains_cases() -> list[Case]:
    return [
        Case(f"gains-{k}-{c}", lambda ws, k=k, c=c: GAINS_COMMANDS[c](ws, GAINS[k](ws)))
        for k in GAINS
        for c in GAINS_COMMANDS
    ]


def _results_setup(k: str, c: str) -> Callable[[Path], list[str]]:
    def setup(ws: Path) -> list[str]:
        RESULTS[k](ws)
        return RESULTS_COMMANDS[c](str(ws / ("file.txt" if k == "dir-is-file" else R)))

    return setup


def _results_cases() -> list[Case]:
    return [
        Case(f"results-{k}-{c}", _results_setup(k, c)) for k in RESULTS for c in RESULTS_COMMANDS
    ]


def _gains_edit(edit: Callable[[dict], None]) -> Callable[[Path], list[str]]:
    def setup(ws: Path) -> list[str]:
        p = ws / E / "gains.json"
        d = json.loads(p.read_text())
        edit(d)
        p.write_text(json.dumps(d))
        return ["verify", str(ws / E), "--samples", "50"]

    return setup


def _export_text(text: str | bytes, name: str = "gains.json") -> Callable[[Path], list[str]]:
    return lambda ws: (put(ws, f"{E}/{name}", text), ["verify", str(ws / E), "--samples", "50"])[1]


EXPORT_CASES = [
    Case("verify-gains-bigint", _export_text('{"schema_version": ' + "9" * 5000 + "}"), "fail"),
    Case("verify-gains-deep", _export_text("[" * 100_000 + "]" * 100_000), "fail"),
    Case("verify-gains-nan", _gains_edit(lambda d: d["gains"].update(eta2=float("nan"))), "fail"),
    Case("verify-gains-utf8", _export_text(b'{"schema_version": 1, "\xff": 0}'), "fail"),
    Case("verify-gains-huge", _export_text('{"a": "' + "b" * (2 << 20) + '"}'), "fail"),
    Case("verify-gains-tampered", _gains_edit(lambda d: d["gains"].update(c=201.0)), "fail"),
    Case("verify-gains-missing", lambda ws: ((ws / E / "gains.json").unlink(),
                                             ["verify", str(ws / E)])[1], "fail"),
    Case("verify-scenarios-garbage", _export_text(garbage(2000, 5), "scenarios.parquet"), "fail"),
    Case("verify-not-a-dir", lambda ws: ["verify", str(ws / "study.toml")]),
    Case("verify-samples-0", lambda ws: ["verify", str(ws / E), "--samples", "0"]),
    Case("export-gains-tampered", lambda ws: (_gains_edit(lambda d: d["gains"].update(c=2.0))(ws),
                                              ["export", "--gains", str(ws / E / "gains.json"),
                                               "--controller", "stabc", "--out", "out"])[1]),
]  # fmt: skip


def _flag(*argv: str) -> Callable[[Path], list[str]]:
    """argv with ``{S}``, ``{R}``, ``{E}`` replaced by the workspace's study, results, export."""

    def setup(ws: Path) -> list[str]:
        m = {"{S}": str(ws / "study.toml"), "{R}": str(ws / R), "{E}": str(ws / E),
             "{G}": str(ws / "gains.json")}  # fmt: skip
        return [m.get(a, a) for a in argv]

    return setup


FLAG_CASES = [
    Case(f"flag-{i:02d}-{'-'.join(a[:1] + a[2:])}", _flag(*a))
    for i, a in enumerate(
        [
            ("limit", "{S}", "--t-end", "nan"),
            ("dashboard", "{R}"),  # a results dir without study.db
            ("dashboard", "no-such-dir"),
            ("dashboard", "study.toml"),  # a file, not a results dir
            ("dashboard", "{R}", "--port", "-1"),
            ("limit", "{S}", "--t-end", "inf"),
            ("limit", "{S}", "--t-end", "-1"),
            ("limit", "{S}", "--t-end", "0"),
            ("limit", "{S}", "--t-end", "1e300"),
            ("limit", "{S}", "--control-interval", "nan"),
            ("limit", "{S}", "--control-interval", "0"),
            ("limit", "{S}", "--substeps", "0"),
            ("limit", "{S}", "--scenario", "99"),
            ("limit", "{S}", "--scenario", "-1"),
            ("limit", "{S}", "--scenario", "abc"),
            ("bench", "--scenarios", "1000000000"),
            ("bench", "--scenarios", "100000"),
            ("bench", "--scenarios", "0"),
            ("bench", "--scenarios", "-5"),
            ("bench", "--duration", "nan"),
            ("bench", "--duration", "inf"),
            ("bench", "--duration", "-1"),
            ("bench", "--duration", "1e9"),
            ("worst", "{R}", "--popsize", "0"),
            ("worst", "{R}", "--popsize", "-1"),
            ("worst", "{R}", "--maxiter", "-1"),
            ("worst", "{R}", "--maxiter", "0"),
            ("worst", "{R}", "--objective", "speed"),
            ("worst", "{R}", "--seed", "-1"),
            ("worst", "{R}", "--trial", "-1"),
            ("worst", "{R}", "--trial", "99999"),
            ("worst", "{R}", "--controller", "pid"),
            ("sensitivity", "{R}", "-n", "3"),
            ("sensitivity", "{R}", "-n", "0"),
            ("sensitivity", "{R}", "-n", "-4"),
            ("sensitivity", "{R}", "--trial", "99999"),
            ("sensitivity", "{R}", "--seed", "99999999999"),
            ("export", "{R}", "--controller", "stabc", "--out", "out", "--pick", "bogus"),
            ("export", "{R}", "--controller", "stabc", "--out", "out", "--pick", "trial:-1"),
            ("export", "{R}", "--controller", "stabc", "--out", "out", "--pick", "trial:99"),
            ("export", "{R}", "--controller", "stabc", "--out", "out", "--pick", "best:nope"),
            ("export", "--controller", "stabc", "--out", "out"),
            ("export", "{R}", "--gains", "paper", "--controller", "stabc", "--out", "out"),
            ("simulate", "{S}", "--controller", "stabc", "--set", "eta2=nan"),
            ("simulate", "{S}", "--controller", "stabc", "--set", "nope=1"),
            ("simulate", "{S}", "--controller", "stabc", "--set", "eta2"),
            ("simulate", "{S}", "--controller", "stabc", "--plot", "out.txt"),
            ("simulate", "{S}", "--controller", "bsmc", "--gains", "{G}"),
            ("simulate", "{S}", "--controller", "pid"),
            ("report", "{R}", "--format", "pdf"),
            ("tune", "{S}", "--trials", "0", "--results", "tuned"),
            ("tune", "{S}", "--trials", "-1", "--results", "tuned"),
            ("tune", "{S}", "--workers", "0", "--results", "tuned"),
            ("tune", "{S}", "--seed", "-1", "--results", "tuned"),
            ("bounds", "{S}", "--gains", "paper", "--controller", "pid"),
            ("decide", "no-such-dir"),
            ("decide", "study.toml"),  # a file, not a results dir
            ("identify", "{S}", "no-such-log.csv", "--out", "idout"),
            ("identify", "{S}", "study.toml", "--out", "idout"),  # not a log
            ("excite", "{S}", "--kind", "chirp", "--duration", "-1", "--out", "ex.csv"),
            ("excite", "{S}", "--kind", "prbs", "--duration", "nan", "--out", "ex.csv"),
        ]
    )
]

OK_CASES = [
    Case("ok-bounds", _flag("bounds", "{S}", "--gains", "paper"), "ok"),
    Case("ok-simulate", _flag("simulate", "{S}", "--controller", "stabc", "--gains", "{G}"), "ok"),
    Case("ok-worst", _flag("worst", "{R}", "--popsize", "2", "--maxiter", "2"), "ok",
         allow=tuple(f"{R}/worst_{c}.json" for c in controller_names())),
    Case("ok-bench", _flag("bench", "--scenarios", "2", "--duration", "0.01"), "ok"),
]  # fmt: skip


def _symlinked(name: str, argv: tuple[str, ...]) -> Callable[[Path], list[str]]:
    def setup(ws: Path) -> list[str]:
        target = ws / "outside.txt"
        target.write_text("precious\n")
        link = ws / R / name
        if link.exists():
            link.unlink()
        link.symlink_to(target)
        return _flag(*argv)(ws)

    return setup


def _edited_c(ws: Path) -> list[str]:
    """An ehs_controller.c that writes a file when loaded: verify must fail and not load it."""
    p = ws / E / "ehs_controller.c"
    p.write_text(
        p.read_text()
        + "\n#include <stdio.h>\n__attribute__((constructor)) static void ehs_pwn(void) "
        '{ FILE *f = fopen("PWNED", "w"); if (f) fclose(f); }\n'
    )
    return ["verify", str(ws / E), "--samples", "50"]


def _stale_running(ws: Path) -> list[str]:
    """A study.db with a RUNNING trial that has no heartbeat row (a kill -9 after ask)."""
    import optuna

    from ehstune.study import load_study
    from ehstune.tune.runner import TuneOptions, tune

    study = load_study(ws / "study.toml")
    tune(study, TuneOptions(trials=2, results_root=str(ws / "tuned")), workers=1, quiet=True)
    url = f"sqlite:///{ws / 'tuned' / 'adv' / 'study.db'}"
    for s in optuna.get_all_study_summaries(url):
        optuna.load_study(study_name=s.study_name, storage=url).ask()
    return ["tune", str(ws / "study.toml"), "--trials", "3", "--results", "tuned", "--quiet"]


ELSEWHERE = [
    Case("force-deletes-results", _flag("export", "{R}", "--controller", "stabc", "--out", "{R}",
                                        "--force")),
    Case("force-out-dot", _flag("export", "{R}", "--controller", "stabc", "--out", ".",
                                "--force")),
    Case("force-out-dotdot", _flag("export", "{R}", "--controller", "stabc", "--out", "..",
                                   "--force")),
    Case("export-out-is-file", _flag("export", "{R}", "--controller", "stabc", "--out",
                                     "study.toml")),
    Case("verify-build-dir-is-file", _flag("verify", "{E}", "--samples", "50", "--build-dir",
                                           "study.toml"), slow=True),
    Case("verify-loads-edited-c", _edited_c, "fail", slow=True),
    Case("symlink-report-md", _symlinked("report.md", ("report", "{R}", "--format", "md")),
         allow=(R,), slow=True),
    Case("symlink-worst-json", _symlinked("worst_stabc.json", ("worst", "{R}", "--controller",
                                          "stabc", "--popsize", "1", "--maxiter", "1")),
         allow=(R,)),
    Case("symlink-sensitivity-csv", _symlinked("sensitivity_stabc.csv", (
        "sensitivity", "{R}", "--controller", "stabc", "-n", "2")), allow=(R,)),
    # refused: the heartbeat thread and the workers would each see another database
    Case("tune-storage-memory", _flag("tune", "{S}", "--storage", "sqlite:///:memory:",
                                      "--results", "tuned", "--quiet"),
         allow=("tuned",), slow=True),
    Case("tune-results-is-file", _flag("tune", "{S}", "--results", "study.toml", "--quiet")),
    Case("tune-resume-stale-running", _stale_running, "ok", allow=("tuned",),
         slow=True),
]  # fmt: skip

ALL = [
    *_study_cases(),
    *_gains_cases(),
    *_results_cases(),
    *EXPORT_CASES,
    *FLAG_CASES,
    *OK_CASES,
    *ELSEWHERE,
]


def _param(c: Case) -> object:
    marks = []
    if c.owner:
        marks.append(pytest.mark.xfail(strict=False, reason=f"fixed on branch {c.owner}"))
    if c.slow:
        marks.append(pytest.mark.slow)
    return pytest.param(c, id=c.id, marks=marks)


@pytest.mark.parametrize("case", [_param(c) for c in ALL])
def test_case(case: Case, ws: Path, tally: Tally) -> None:
    argv = case.setup(ws)
    res = run_case(
        argv, ws, case.expect, case.allow, timeout=300.0 if case.slow else 120.0
    )  # a hang is endless; a loaded CI is not
    tally.add(res, case.owner)
    assert not res.problems, res.describe()
    if case.expect == "error":
        assert "error" in res.stderr or res.stderr.startswith("usage") or "argument" in res.stderr


def test_catalogue_covers_every_command() -> None:
    from ehstune.cli import COMMANDS

    used = {a for c in ALL for a in [c.id]}  # ids name the command
    for cmd in COMMANDS:
        assert any(cmd in i for i in used), cmd


def test_pristine_workspace_is_valid(pristine: Path, tmp_path: Path, tally: Tally) -> None:
    """The damage is what fails: the undamaged inputs pass (export verifies, exit 0)."""
    ws = tmp_path / "ws"
    shutil.copytree(pristine, ws)
    res = run_case(["export", str(ws / R), "--controller", "bsmc", "--out", "out2",
                    "--pick", "trial:0"], ws, "ok", allow=("out2",))  # fmt: skip
    tally.add(res, None)
    assert not res.problems, res.describe()
