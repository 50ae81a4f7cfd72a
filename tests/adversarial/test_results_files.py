"""Every file of a results directory damaged, on the full workspace (every study section).

- Optional files (``limit.json``, ``sensitivity_<controller>.csv``, ``worst_<controller>.json``):
  the report still exits 0 and says "unreadable: FILE: why" in that file's section; the
  other commands that take a results directory never read them and still succeed.
- Required files (``study.json``, ``trials.parquet``, ``scenarios.parquet``): one line naming
  the file, exit 2.

The cases the issue lists are run as they are; hypothesis draws the others over each file's
schema (wrong types, missing keys, NaN, huge numbers, deep nesting, non-UTF-8, ragged rows).
The readers' own contract (:mod:`ehstune.tune.resultsfiles`: data or ``UnreadableFile``, and
the data they pass is what the report's sections can show) is checked in-process with more
examples, since a report through the CLI takes seconds.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehstune.tune import resultsfiles

from .cases import DEEP_JSON, MIB
from .harness import Result, Tally, run_case
from .test_fuzz import JSON_VALUES, _edit, _judge, workspace
from .workspace import FULL

CONTROLLERS = ("stabc", "pidf")
SENS = [f"sensitivity_{c}.csv" for c in CONTROLLERS]
WORST = [f"worst_{c}.json" for c in CONTROLLERS]
#: What ``report`` writes into the results directory (and nothing else there).
REPORT_OUT = tuple(
    f"{FULL}/{n}" for n in ("report.md", "report.html", "fronts.csv", "dominance.csv", "*.png")
)
REPORT = ["report", FULL, "--no-worst", "--format", "md"]


def _settings(n: int) -> Any:
    return settings(
        max_examples=n,
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
        derandomize=True,
    )


def put(path: Path, content: bytes | str) -> None:
    """Replace ``path`` by ``content`` (bytes), or by an empty directory (``"dir"``)."""
    path.unlink(missing_ok=True)
    if content == "dir":
        path.mkdir()
    else:
        assert isinstance(content, bytes)
        path.write_bytes(content)


# ---- hostile content ----------------------------------------------------------------------

HOSTILE_VALUES = (
    st.sampled_from([None, "abc", "1.0", "", True, False, [], {}, [1, 2, 3], -1, -1e308, 1e308])
    | st.just(float("nan"))
    | st.just(10**30)
    | JSON_VALUES
)


def _delete(doc: Any, path: list[int]) -> Any:
    """Remove the node that the index choices in ``path`` reach (a key or a list item)."""
    if not isinstance(doc, dict | list) or not doc:
        return doc
    keys = list(doc) if isinstance(doc, dict) else list(range(len(doc)))
    k = keys[path[0] % len(keys)] if path else keys[0]
    if len(path) <= 1 or not isinstance(doc[k], dict | list) or not doc[k]:
        del doc[k]
    else:
        _delete(doc[k], path[1:])
    return doc


@st.composite
def damaged_json(draw: st.DrawFn, valid: bytes) -> bytes:
    """``valid`` (a JSON object) with one node replaced or removed, or broken as bytes."""
    doc = json.loads(valid)
    kind = draw(st.sampled_from(["replace", "replace", "delete", "bytes"]))
    path = draw(st.lists(st.integers(0, 50), max_size=4))
    if kind == "replace":
        return json.dumps(_edit(doc, path, draw(HOSTILE_VALUES))).encode()
    if kind == "delete":
        return json.dumps(_delete(doc, path)).encode()
    how = draw(st.sampled_from(["cut", "non-utf8", "nul", "list", "deep", "scalar"]))
    pos = draw(st.integers(0, len(valid)))
    return {
        "cut": valid[:pos],
        "non-utf8": valid[:pos] + b"\xff\xfe" + valid[pos:],
        "nul": valid[:pos] + b"\x00" + valid[pos:],
        "list": b"[" + valid + b"]",
        "deep": b'{"study": ' + b"[" * 40 + b"]" * 40 + b"}",
        "scalar": b"3.5",
    }[how]


CSV_CELLS = ["abc", "", "nan", "inf", "-inf", "1e999", "x" * 300, '"', "1,2", " 0.5", "0x10"]


@st.composite
def damaged_csv(draw: st.DrawFn, valid: bytes) -> bytes | str:
    """``valid`` (a sensitivity table) with a hostile cell, a ragged row, a broken header,
    broken bytes, or replaced by a directory (``"dir"``)."""
    rows = [r.split(",") for r in valid.decode().splitlines()]
    kind = draw(st.sampled_from(["cell", "cell", "ragged", "header", "bytes", "empty", "dir"]))
    i = draw(st.integers(1, len(rows) - 1))
    j = draw(st.integers(0, len(rows[0]) - 1))
    if kind == "cell":
        rows[i][j] = draw(st.sampled_from(CSV_CELLS) | st.text(max_size=6))
    elif kind == "ragged":
        rows[i] = rows[i][:j] if draw(st.booleans()) else [*rows[i], "0.1"]
    elif kind == "header":
        rows[0][j] = draw(st.sampled_from(["", "s1", "ST ", "objective"]))
    elif kind == "empty":
        return b"" if draw(st.booleans()) else valid.splitlines(keepends=True)[0]
    elif kind == "dir":
        return "dir"
    text = "\n".join(",".join(r) for r in rows).encode()
    if kind == "bytes":
        pos = draw(st.integers(0, len(text)))
        text = text[:pos] + draw(st.sampled_from([b"\xff", b"\x00", b"\xc3"])) + text[pos:]
    return text


def _valid(full_pristine: Path, name: str) -> bytes:
    return (full_pristine / FULL / name).read_bytes()


def _reader_result(ws: Path, name: str) -> str | None:
    """``None`` when ehstune's reader accepts the file, else its "FILE: why"."""
    d = ws / FULL
    try:
        if name == "limit.json":
            resultsfiles.read_limit(d)
        elif name.startswith("sensitivity_"):
            resultsfiles.read_sensitivity(d, name.removeprefix("sensitivity_").removesuffix(".csv"))
        else:
            resultsfiles.read_worst(d, name.removeprefix("worst_").removesuffix(".json"))
    except resultsfiles.UnreadableFile as err:
        return str(err)
    return None


# ---- the report data of the full workspace (in-process checks) ---------------------------


@pytest.fixture(scope="module")
def full_report(full_pristine: Path) -> Any:
    """The report of the pristine full workspace, built in-process (no files written)."""
    from ehstune.report.build import build_report

    return build_report(full_pristine / FULL, worst=False)


@pytest.fixture(scope="module")
def deployable(full_report: Any) -> tuple[str, ...]:
    """Controllers whose worst case the report reads (its deployable points)."""
    return tuple(full_report.decision.worst)


# slow: the first test of the module builds the full workspace and its report (450 s CPU on
# a cold numba cache, 2026-12-25); marked so that the module starts first (tests/conftest.py)
@pytest.mark.slow
def test_the_full_workspace_has_every_file_and_section(full_report: Any) -> None:
    d = full_report.data
    st_ = d.study
    assert st_.governor.on and st_.reference.kind == "multisine" and st_.plant.valve_order == 2
    assert st_.has_effects and d.scenarios.has_effects and st_.sensors.speed == "difference"
    assert max(d.scenarios.effect("delay_samples")) == 1.0
    assert max(d.scenarios.effect("load_torque")) > 0.0
    assert d.limit is not None and set(d.sensitivity) == set(CONTROLLERS) and not d.unreadable
    assert full_report.decision.worst  # some point is deployable: its worst case is read
    assert all(w.status in ("ok", "stale") for w in full_report.decision.worst.values())
    for c in CONTROLLERS:
        assert d.controllers[c].recommended is not None
    assert any(c.startswith("governor_") for c in d.controllers["stabc"].trials.columns)


@pytest.fixture(scope="module")
def full_results(full_pristine: Path) -> Any:
    from ehstune.tune.results import load_results

    return load_results(full_pristine / FULL)


def _shows(d: Any, res: Any, ws: Path, name: str) -> None:
    """The report's consumers of ``name`` accept what its reader returned."""
    from ehstune.report import findings
    from ehstune.report.appendix import extras_blocks
    from ehstune.report.limits import limit_comparison, limit_value, valve_text
    from ehstune.report.robustness import read_worst
    from ehstune.report.verdict import _limit
    from ehstune.tune.recommended import trial_gains, trial_row_governor

    r = ws / FULL
    if name == "limit.json":
        lim = resultsfiles.read_limit(r)
        e = replace(d, limit=lim)
        extras_blocks(e), _limit(e), limit_comparison(e), limit_value(e), valve_text(lim, 2)
        findings._limit_lines(lim)
    elif name.startswith("sensitivity_"):
        c = name.removeprefix("sensitivity_").removesuffix(".csv")
        df = resultsfiles.read_sensitivity(r, c)
        extras_blocks(replace(d, sensitivity={c: df}))
        findings._sensitivity_lines(r, [c])
    else:
        c = name.removeprefix("worst_").removesuffix(".json")
        n, g = trial_gains(res, c)
        w = read_worst(replace(d, path=r), c, n, g, trial_row_governor(res, c, n))
        assert w.status in ("ok", "stale")
        findings._worst_lines(r, [c])


@pytest.mark.parametrize("name", ["limit.json", SENS[0], WORST[0]])
def test_readers_accept_or_refuse_in_one_line(
    name: str, full_pristine: Path, full_report: Any, full_results: Any
) -> None:
    """Data the report can show, or UnreadableFile: nothing else, over many damaged files."""
    valid = _valid(full_pristine, name)
    strategy = damaged_csv(valid) if name.endswith(".csv") else damaged_json(valid)

    @_settings(30)
    @given(content=strategy)
    def check(content: bytes | str) -> None:
        with tempfile.TemporaryDirectory(prefix="adv-reader-") as tmp:
            ws = Path(tmp)  # the one file is all that its reader and its consumers read
            (ws / FULL).mkdir(parents=True)
            put(ws / FULL / name, content)
            why = _reader_result(ws, name)
            if why is None:
                _shows(full_report.data, full_results, ws, name)
            else:
                assert why.startswith(f"{name}: ") and "\n" not in why and len(why) < 400

    check()


# ---- optional files through the real CLI ------------------------------------------------


def _check_report(ws: Path, res: Result, damaged: list[str], deployable: tuple[str, ...]) -> None:
    assert res.rc == 0, res.describe()
    md = (ws / FULL / "report.md").read_text(encoding="utf-8")
    for name in damaged:
        why = _reader_result(ws, name)
        if why is None:
            continue
        shown = name.startswith(("limit", "sensitivity")) or name in (
            f"worst_{c}.json" for c in deployable
        )
        if shown:
            assert f"unreadable: {name}: " in md, (name, why)


#: The issue's cases, one results directory each: limit.json, the two sensitivity tables and
#: both worst-case files damaged together.
LIMIT_CASES: dict[str, bytes] = {
    "not-json": b'{"rms_error_deg": 0.4, ',
    "not-utf8": b'{"rms_error_deg": 0.4, "status": "\xff\xfe"}',
    "list": b"[0.4, 1]",
    "deep": DEEP_JSON.encode(),
    "strings-for-numbers": (
        b'{"rms_error_deg": "0.4", "status": "x", "window": ["0", "1"], '
        b'"plant_model": {"valve_included": true, "valve_damping": "0.7"}}'
    ),
    "nulls-for-numbers": (
        b'{"rms_error_deg": null, "window": [null, null], "plant_model": {"valve_included": '
        b'true, "valve_bandwidth_hz": null, "valve_damping": null, "load_included": true}}'
    ),
}
HEADER = b"objective,factor,S1,S1_conf,ST,ST_conf\n"
SENS_CASES: list[tuple[bytes | str, bytes | str]] = [
    (b"", HEADER + b"rms_error_deg,friction,abc,0.1,0.2,0.1\n"),  # empty; S1=abc
    (HEADER[:-3] + b"\xff\n", HEADER + b"a,b,0.1,0.1\n"),  # non-UTF-8; ragged (short)
    ("dir", HEADER),  # a directory; no rows
    (b"\x00", HEADER + b"a,b,1,1,1,1,1\n"),  # a NUL byte; ragged (long)
    (HEADER + b"a,b,inf,1,1,1\n", HEADER + b"a,b,1e999,1,1,1\n"),  # infinite
    (HEADER.replace(b"S1", b"s1"), b'"\n'),  # another header; an open quote
]
WORST_CASES: list[bytes | str] = [
    b"[]", b'{"trial": 3, \xff}', b'{"value": "4.3"}', b"{" * 100_000, b"null", "dir",
]  # fmt: skip


def _damage_all(ws: Path, i: int) -> list[str]:
    put(ws / FULL / "limit.json", list(LIMIT_CASES.values())[i])
    for name, content in zip(SENS, SENS_CASES[i], strict=True):
        put(ws / FULL / name, content)
    for name in WORST:
        put(ws / FULL / name, WORST_CASES[i])
    return ["limit.json", *SENS, *WORST]


def test_report_goes_on_past_damaged_optional_files(
    full_pristine: Path, deployable: tuple[str, ...], tally: Tally
) -> None:
    """Through the CLI: limit.json not JSON, sensitivity empty and S1=abc, worst = []."""
    with workspace(full_pristine) as ws:
        damaged = _damage_all(ws, 0)
        res = run_case(REPORT, ws, "ok", allow=REPORT_OUT, timeout=300)
        _judge(res, tally)
        _check_report(ws, res, damaged, deployable)


@pytest.mark.parametrize("i", range(1, len(LIMIT_CASES)), ids=list(LIMIT_CASES)[1:])
def test_report_sections_say_unreadable(
    i: int, full_pristine: Path, deployable: tuple[str, ...]
) -> None:
    """The other cases, in-process (the report's data and text, no figures): each damaged
    file's section says "unreadable: FILE: why"."""
    from ehstune.report.build import build_report
    from ehstune.report.render import report_blocks, to_markdown

    with workspace(full_pristine) as ws:
        damaged = _damage_all(ws, i)
        rep = build_report(ws / FULL, worst=False)
        md = to_markdown(rep.data, report_blocks(rep, {}), {})
        for name in damaged:
            why = _reader_result(ws, name)
            assert why is not None, name
            if name.startswith("worst_"):
                c = name.removeprefix("worst_").removesuffix(".json")
                if c in deployable:
                    assert rep.decision.worst[c].status == "unreadable"
                    assert f"unreadable: {name}: " in md
            else:
                assert rep.data.unreadable[name] == why.removeprefix(f"{name}: ")
                assert f"unreadable: {name}: " in md


@_settings(1)
@given(data=st.data())
def test_fuzz_optional_files_through_report(
    data: Any, full_pristine: Path, deployable: tuple[str, ...], tally: Tally
) -> None:
    """limit.json, one sensitivity table and one worst-case file drawn over their schemas,
    together, through the CLI: the report goes on."""
    valid = {n: _valid(full_pristine, n) for n in ("limit.json", SENS[0], WORST[1])}
    contents = {
        "limit.json": data.draw(damaged_json(valid["limit.json"])),
        SENS[0]: data.draw(damaged_csv(valid[SENS[0]])),
        WORST[1]: data.draw(damaged_json(valid[WORST[1]])),
    }
    with workspace(full_pristine) as ws:
        for name, content in contents.items():
            put(ws / FULL / name, content)
        res = run_case(REPORT, ws, "ok", allow=REPORT_OUT, timeout=300)
        _judge(res, tally)
        _check_report(ws, res, list(contents), deployable)


OTHER_COMMANDS: dict[str, tuple[list[str], tuple[str, ...]]] = {
    "simulate": (["simulate", FULL, "--controller", "stabc"], ()),
    "export": (["export", FULL, "--controller", "pidf", "--out", "out"], ("out",)),
    "worst": (["worst", FULL, "--popsize", "1", "--maxiter", "1"], (f"{FULL}/worst_*.json",)),
    "sensitivity": (["sensitivity", FULL, "-n", "2"], tuple(f"{FULL}/{s}" for s in SENS)),
}  # fmt: skip


@pytest.mark.parametrize("command", list(OTHER_COMMANDS))
def test_other_commands_ignore_damaged_optional_files(
    command: str, full_pristine: Path, tally: Tally
) -> None:
    argv, allow = OTHER_COMMANDS[command]
    with workspace(full_pristine) as ws:
        put(ws / FULL / "limit.json", b"[" * 100_000)
        for name in (*SENS, *WORST):
            put(ws / FULL / name, b"\xff\xfe")
        _judge(run_case(argv, ws, "ok", allow=allow, timeout=300), tally)


# ---- required files ----------------------------------------------------------------------


def _frame(name: str, edit: Callable[[pd.DataFrame], None]) -> Callable[[Path], None]:
    def f(ws: Path) -> None:
        p = ws / FULL / name
        df = pd.read_parquet(p)
        edit(df)
        if name == "trials.parquet":
            df.to_parquet(p, index=False)
        else:
            df.to_parquet(p)

    return f


def _col(col: str, value: Any, row: int | None = None) -> Callable[[pd.DataFrame], None]:
    def edit(df: pd.DataFrame) -> None:
        if row is None:
            df[col] = value
        else:
            df[col] = df[col].astype(object)
            df.loc[df.index[row % len(df)], col] = value

    return edit


def _resealed_scenarios(edit: Callable[[pd.DataFrame], None]) -> Callable[[Path], None]:
    """Edit scenarios.parquet and write its new digest into study.json (as a hand-edited
    directory would), so that only the reader's own checks can refuse it."""
    from unittest import mock

    from ehstune.sim.scenarios import ScenarioSet

    def f(ws: Path) -> None:
        _frame("scenarios.parquet", edit)(ws)
        with mock.patch("ehstune.sim.scenarios._check_frame", lambda df, src: None):
            frame = pd.read_parquet(ws / FULL / "scenarios.parquet")
            digest = ScenarioSet.from_frame(frame).digest()
        meta = json.loads((ws / FULL / "study.json").read_text())
        meta["scenario_digest"] = digest
        (ws / FULL / "study.json").write_text(json.dumps(meta))

    return f


REQUIRED_CASES: dict[str, Callable[[Path], None]] = {
    "governor-down-7": _frame("trials.parquet", _col("governor_down", 7.0)),
    "governor-down-string": _frame("trials.parquet", _col("governor_down", "0.7")),
    "rms-all-nan": _frame("trials.parquet", _col("rms_error_deg", float("nan"))),
    "valve-bandwidth-negative": _resealed_scenarios(_col("valve_bandwidth", -150.0)),
    "delay-half-sample": _resealed_scenarios(_col("delay_samples", 0.5)),
}
REQUIRED_COMMANDS = {
    "report": REPORT,
    **{k: v[0] for k, v in OTHER_COMMANDS.items()},
}


@pytest.mark.parametrize("command", list(REQUIRED_COMMANDS))
@pytest.mark.parametrize("case", list(REQUIRED_CASES))
def test_damaged_required_file_is_one_line(
    case: str, command: str, full_pristine: Path, tally: Tally
) -> None:
    """governor_* columns validated (down = 7, a string), rms_error_deg all NaN, a negative
    valve bandwidth: one line naming the file, exit 2, for every command."""
    with workspace(full_pristine) as ws:
        REQUIRED_CASES[case](ws)
        res = run_case(REQUIRED_COMMANDS[command], ws, "error", timeout=300)
        _judge(res, tally)
        name = "scenarios.parquet" if case.startswith(("valve", "delay")) else "trials.parquet"
        assert name in res.stderr and "digest" not in res.stderr, res.stderr


TRIAL_COLUMNS = [
    "governor_down", "governor_tolerance_deg", "governor_up", "governor_floor", "rms_error_deg",
    "saturation", "c", "kp", "trial", "state", "feasible", "margin_lmi", "duration_s",
]  # fmt: skip
SCENARIO_COLUMNS = [
    "valve_bandwidth", "valve_damping", "load_torque", "load_time", "delay_samples",
    "noise_seed", "friction", "switch_time",
]  # fmt: skip
CELLS = st.sampled_from(
    [float("nan"), float("inf"), -1.0, 0.0, 7.0, 1e308, -1e308, 0.5, 17, "x", "0.7", None, True]
)


@_settings(24)
@given(
    target=st.sampled_from(["trials.parquet", "scenarios.parquet", "study.json"]),
    column=st.integers(0, 100),
    value=CELLS,
    row=st.none() | st.integers(0, 20),
    path=st.lists(st.integers(0, 50), max_size=5),
    jvalue=HOSTILE_VALUES,
)
def test_fuzz_required_files(
    target: str,
    column: int,
    value: Any,
    row: int | None,
    path: list[int],
    jvalue: Any,
    full_pristine: Path,
    tally: Tally,
) -> None:
    """A cell of trials.parquet (governor_*, metrics, gains, ...), of scenarios.parquet (the
    deployment factors, ...) or a node of study.json replaced: success or one line."""
    with workspace(full_pristine) as ws:
        if target == "study.json":
            p = ws / FULL / target
            p.write_text(json.dumps(_edit(json.loads(p.read_text()), path, jvalue)))
        else:
            cols = TRIAL_COLUMNS if target == "trials.parquet" else SCENARIO_COLUMNS
            try:
                _frame(target, _col(cols[column % len(cols)], value, row))(ws)
            except (TypeError, ValueError, OverflowError):  # pyarrow cannot store it
                return
        argv = ["simulate", FULL, "--controller", "stabc"]
        _judge(run_case(argv, ws, "any", timeout=300), tally)


def test_huge_limit_file_is_unreadable_not_read(full_pristine: Path) -> None:
    with workspace(full_pristine) as ws:
        put(ws / FULL / "limit.json", b'{"x": "' + b"y" * 17 * MIB + b'"}')
        why = _reader_result(ws, "limit.json")
        assert why is not None and "above the limit" in why
