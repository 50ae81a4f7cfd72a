"""The catalogue: hostile inputs for every command, each a :class:`Case`.

A case's ``setup(ws)`` damages a copy of the workspace (:mod:`workspace`) and returns the argv.
``owner`` names the branch whose fix the case waits for (the test marks it xfail).
"""

from __future__ import annotations

import json
import os
import random
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from .workspace import STUDY_TOML

BIG = "9" * 5000
DEEP_JSON = "[" * 100_000 + "]" * 100_000
DEEP_TOML = "[" * 3000 + "]" * 3000
MIB = 1 << 20


@dataclass(frozen=True)
class Case:
    id: str
    setup: Callable[[Path], list[str]]
    expect: str = "error"  # "error" (exit 2, one line), "fail" (exit 1) or "ok"
    allow: tuple[str, ...] = ()
    owner: str | None = None  # "tune" or "files": fixed on that branch
    slow: bool = False


def put(ws: Path, rel: str, content: str | bytes) -> str:
    p = ws / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        p.write_bytes(content)
    else:
        p.write_text(content, encoding="utf-8")
    return str(p)


def fifo(ws: Path, rel: str) -> str:
    p = ws / rel
    if p.exists():
        p.unlink()
    os.mkfifo(p)
    return str(p)


def garbage(n: int, seed: int) -> bytes:
    return random.Random(seed).randbytes(n)


# ---- study files -------------------------------------------------------------------------


def _study_text(edit: Callable[[str], str]) -> Callable[[Path], str]:
    return lambda ws: put(ws, "bad.toml", edit(STUDY_TOML))


def _plant(line: str) -> Callable[[str], str]:
    return lambda t: t + f"\n[plant]\n{line}\n"


STUDIES: dict[str, Callable[[Path], str]] = {
    "bigint-seed": _study_text(lambda t: t.replace("seed = 3", f"seed = {BIG}")),
    "int65-seed": _study_text(lambda t: t.replace("seed = 3", f"seed = {2**64}")),
    "deep-array": _study_text(lambda t: t.replace('description = "adversarial suite"',
                                                  f"description = {DEEP_TOML}")),
    "deep-inline-table": _study_text(lambda t: t + "\n[report]\nweights = " + "{a = " * 2000
                                     + "1" + "}" * 2000 + "\n"),
    "nan-duration": _study_text(lambda t: t.replace("duration = 0.05", "duration = nan")),
    "inf-A": _study_text(_plant("A = inf")),
    "overflow-beta": _study_text(_plant("beta = 1e999")),
    "tiny-A": _study_text(_plant("A = 1e-30")),
    "huge-beta": _study_text(_plant("beta = 1e300")),
    "negative-kt": _study_text(_plant("kt = -1.0")),
    "huge-I": _study_text(_plant("I = 1e30")),
    "name-newline": _study_text(lambda t: t.replace('name = "adv"', 'name = "nl\\n"')),
    "name-dotdot": _study_text(lambda t: t.replace('name = "adv"', 'name = "../evil"')),
    "name-comment": _study_text(lambda t: t.replace('name = "adv"', 'name = "a*/b"')),
    "memory": _study_text(lambda t: t.replace("population = 2", "population = 4096")
                          .replace("scenarios = 2", "scenarios = 65536")
                          .replace("duration = 0.05", "duration = 3600.0")),
    "huge-file": _study_text(lambda t: t.replace('"adversarial suite"', '"' + "x" * 2 * MIB
                                                 + '"')),
    "invalid-utf8": lambda ws: put(ws, "bad.toml", STUDY_TOML.encode() + b"\n# \xff\xfe\n"),
    "bom": lambda ws: put(ws, "bad.toml", "\ufeff" + STUDY_TOML),
    "binary": lambda ws: put(ws, "bad.toml", garbage(4096, 1)),
    "empty": lambda ws: put(ws, "bad.toml", ""),
    "fifo": lambda ws: fifo(ws, "bad.toml"),
    "directory": lambda ws: str(ws / "results"),
    "missing": lambda ws: str(ws / "nope.toml"),
    "dev-zero": lambda ws: "/dev/zero",
    "unknown-deep-key": _study_text(lambda t: t.replace("switch_time = 0.02",
                                                        "switch_time = 0.02\nwhen = 1")),
}  # fmt: skip

STUDY_COMMANDS: dict[str, Callable[[str], list[str]]] = {
    "bounds": lambda s: ["bounds", s],
    "simulate": lambda s: ["simulate", s, "--controller", "stabc"],
    "tune": lambda s: ["tune", s, "--results", "tuned", "--quiet"],
    "limit": lambda s: ["limit", s, "--out", "limit.json"],
    "export": lambda s: ["export", "--gains", "paper", "--study", s, "--controller", "stabc",
                         "--out", "out"],
}  # fmt: skip

# ---- flat gains files --------------------------------------------------------------------

GAINS: dict[str, Callable[[Path], str]] = {
    "bigint": lambda ws: put(ws, "bad.json", '{"c": ' + BIG + "}"),
    "int65": lambda ws: put(ws, "bad.json", '{"c": ' + str(2**70) + "}"),
    "deep": lambda ws: put(ws, "bad.json", '{"c": ' + DEEP_JSON + "}"),
    "deep-33": lambda ws: put(ws, "bad.json", '{"c": ' + "[" * 33 + "]" * 33 + "}"),
    "nan": lambda ws: put(ws, "bad.json", '{"c": NaN}'),
    "infinity": lambda ws: put(ws, "bad.json", '{"c": -Infinity}'),
    "overflow": lambda ws: put(ws, "bad.json", '{"c": 1e999}'),
    "list": lambda ws: put(ws, "bad.json", "[1, 2]"),
    "string-value": lambda ws: put(ws, "bad.json", '{"c": "200"}'),
    "null-value": lambda ws: put(ws, "bad.json", '{"c": null}'),
    "bool-value": lambda ws: put(ws, "bad.json", '{"c": true}'),
    "unknown-gain": lambda ws: put(ws, "bad.json", '{"mass": 1.0}'),
    "eps-given": lambda ws: put(ws, "bad.json", '{"eps": 0.1}'),
    "negative": lambda ws: put(ws, "bad.json", '{"k1": -5}'),
    "huge-file": lambda ws: put(ws, "bad.json", '{"c": 1' + " " * 2 * MIB + "}"),
    "invalid-utf8": lambda ws: put(ws, "bad.json", b'{"c": 1, "\xff": 2}'),
    "empty": lambda ws: put(ws, "bad.json", ""),
    "fifo": lambda ws: fifo(ws, "bad.json"),
    "directory": lambda ws: str(ws / "export"),
}

GAINS_COMMANDS: dict[str, Callable[[Path, str], list[str]]] = {
    "simulate": lambda ws, g: ["simulate", str(ws / "study.toml"), "--controller", "stabc",
                               "--gains", g],
    "bounds": lambda ws, g: ["bounds", str(ws / "study.toml"), "--gains", g,
                             "--controller", "stabc"],
    "export": lambda ws, g: ["export", "--gains", g, "--controller", "stabc", "--out", "out"],
}  # fmt: skip

# ---- results directories -----------------------------------------------------------------

R = "results/adv"


def _meta(edit: Callable[[dict], object]) -> Callable[[Path], None]:
    def f(ws: Path) -> None:
        p = ws / R / "study.json"
        d = json.loads(p.read_text())
        out = edit(d)
        p.write_text(json.dumps(d if out is None else out))

    return f


def _trials(edit: Callable[[pd.DataFrame], pd.DataFrame]) -> Callable[[Path], None]:
    def f(ws: Path) -> None:
        p = ws / R / "trials.parquet"
        edit(pd.read_parquet(p)).to_parquet(p, index=False)

    return f


def _scen(edit: Callable[[pd.DataFrame], pd.DataFrame]) -> Callable[[Path], None]:
    def f(ws: Path) -> None:
        p = ws / R / "scenarios.parquet"
        edit(pd.read_parquet(p)).to_parquet(p)

    return f


def _set(df: pd.DataFrame, col: str, value: object) -> pd.DataFrame:
    df[col] = value
    return df


def _truncate(name: str, keep: float) -> Callable[[Path], None]:
    def f(ws: Path) -> None:
        p = ws / R / name
        b = p.read_bytes()
        p.write_bytes(b[: int(len(b) * keep)])

    return f


def _flip(name: str, seed: int) -> Callable[[Path], None]:
    def f(ws: Path) -> None:
        p = ws / R / name
        b = bytearray(p.read_bytes())
        rng = random.Random(seed)
        for _ in range(8):
            b[rng.randrange(len(b))] ^= 0xFF
        p.write_bytes(bytes(b))

    return f


RESULTS: dict[str, Callable[[Path], object]] = {
    "no-study-json": lambda ws: (ws / R / "study.json").unlink(),
    "study-json-not-json": lambda ws: put(ws, f"{R}/study.json", "{not json"),
    "study-json-bigint": lambda ws: put(ws, f"{R}/study.json", '{"seed": ' + BIG + "}"),
    "study-json-deep": lambda ws: put(ws, f"{R}/study.json", DEEP_JSON),
    "study-json-nan": _meta(lambda d: d.update(seed=float("nan"))),
    "study-json-array": lambda ws: put(ws, f"{R}/study.json", "[]"),
    "study-json-invalid-utf8": lambda ws: put(ws, f"{R}/study.json", b'{"config": "\xff"}'),
    "study-json-no-config": _meta(lambda d: d.pop("config")),
    "study-json-bad-config": _meta(lambda d: d["config"]["study"].update(name="a b")),
    "study-json-bad-seed": _meta(lambda d: d.update(seed="three")),
    "study-json-bounds": _meta(lambda d: d.update(bounds={"delta0": "x"})),
    "study-json-created": _meta(lambda d: d.update(created_utc="<script>alert(1)</script>")),
    "study-json-digest": _meta(lambda d: d.update(scenario_digest="0" * 64)),
    "study-json-count": _meta(lambda d: d.update(n_scenarios=7)),
    "study-json-huge": lambda ws: put(ws, f"{R}/study.json", '{"x": "' + "y" * 17 * MIB + '"}'),
    "trials-garbage": lambda ws: put(ws, f"{R}/trials.parquet", garbage(3000, 2)),
    "trials-truncated": _truncate("trials.parquet", 0.6),
    "trials-flipped": _flip("trials.parquet", 3),
    "trials-empty-file": lambda ws: put(ws, f"{R}/trials.parquet", b""),
    "trials-no-column": _trials(lambda df: df.drop(columns=["rms_error_deg"])),
    "trials-str-trial": _trials(lambda df: _set(df, "trial", df["trial"].astype(str))),
    "trials-str-metric": _trials(lambda df: _set(df, "chattering", "x")),
    "trials-controller": _trials(lambda df: _set(df, "controller", "pid")),
    "trials-duplicate": _trials(lambda df: pd.concat([df, df])),
    "trials-negative": _trials(lambda df: _set(df, "trial", -1)),
    "trials-directory": lambda ws: ((ws / R / "trials.parquet").unlink(),
                                    (ws / R / "trials.parquet").mkdir()),
    "scenarios-garbage": lambda ws: put(ws, f"{R}/scenarios.parquet", garbage(3000, 4)),
    "scenarios-truncated": _truncate("scenarios.parquet", 0.5),
    "scenarios-nan": _scen(lambda df: _set(df, "leakage_scale", float("nan"))),
    "scenarios-negative-friction": _scen(lambda df: _set(df, "friction", -1.0)),
    "scenarios-no-column": _scen(lambda df: df.drop(columns=["rel_beta"])),
    "scenarios-str-column": _scen(lambda df: _set(df, "friction", "x")),
    "scenarios-empty": _scen(lambda df: df.iloc[:0]),
    "scenarios-changed": _scen(lambda df: _set(df, "friction", 1.0)),
    "dir-is-file": lambda ws: put(ws, "file.txt", "x"),
}  # fmt: skip

RESULTS_COMMANDS: dict[str, Callable[[str], list[str]]] = {
    "report": lambda r: ["report", r],
    "export": lambda r: ["export", r, "--controller", "stabc", "--out", "out"],
    "sensitivity": lambda r: ["sensitivity", r, "-n", "2"],
    "worst": lambda r: ["worst", r, "--popsize", "1", "--maxiter", "1"],
}
