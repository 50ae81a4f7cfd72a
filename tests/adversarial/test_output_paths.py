"""Every output of every command against hostile targets: one output-path policy.

The outputs are found in the CLI's own parser (:func:`ehstune.cli.build_parser`): an argument
whose type is :class:`ehstune.cli._args.Output` is one, and every other argument must be
listed in :data:`NOT_OUTPUTS`, so an output flag added later is either tried here or fails
:func:`test_every_argument_is_classified` until it is classified. Each output is tried
against a symlink (to a file elsewhere, and dangling), a symlinked folder, a directory or a
file where the other is expected, a FIFO, a read-only target and a file of a results or
export directory that the command does not own; each attempt runs through the adversarial
harness and must end in one clean line (exit 2): no traceback, no hang, nothing written
outside, nothing lost.
"""

from __future__ import annotations

import argparse
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from ehstune.cli import build_parser
from ehstune.cli._args import OUTPUT_KINDS, Output

from .harness import Tally, run_case

R = "results/adv"
E = "export/stabc"

#: Arguments that name no path the command writes: (command, dest).
NOT_OUTPUTS: set[tuple[str, str]] = {
    *{("simulate", d) for d in ("study", "controller", "gains", "set", "trial", "on",
                                "no_governor", "json", "scenario")},
    *{("bench", d) for d in ("scenarios", "duration", "controller", "effects", "json", "study",
                             "trials", "workers")},
    # a server URL for a temporary study, deleted after; a SQLite URL goes through
    # open_storage's own checks (symlinks, folders, lock files: tests/test_storage.py)
    ("bench", "storage"),
    *{("bounds", d) for d in ("study", "gains", "controller", "json")},
    *{("report", d) for d in ("format", "no_worst")},
    *{("decide", d) for d in ("no_worst", "no_margins")},
    *{("tune", d) for d in ("study", "trials", "workers", "seed", "quiet", "replicates")},
    *{("export", d) for d in ("results", "controller", "pick", "gains", "study", "option",
                              "force", "key_file")},
    *{("verify", d) for d in ("dir", "samples", "key_file")},
    *{("limit", d) for d in ("study", "scenario", "json", "t_end", "control_interval",
                             "substeps", "check_grid", "ideal_valve")},
    *{("sensitivity", d) for d in ("controller", "trial", "n", "seed")},
    *{("worst", d) for d in ("controller", "objective", "trial", "seed", "popsize", "maxiter",
                             "json")},
    *{("identify", d) for d in ("study", "logs", "validate", "estimate", "segment", "resample")},
    *{("excite", d) for d in ("study", "kind", "duration", "seed", "gains", "controller")},
    # only reads the storage (that it never creates one is the storage's own test)
    *{("dashboard", d) for d in ("results", "storage", "host", "port")},
}  # fmt: skip


def arguments() -> dict[tuple[str, str], argparse.Action]:
    """(command, dest) → argparse action, for every argument of every subcommand."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = {}
    for cmd, p in sub.choices.items():
        for a in p._actions:
            if a.dest not in ("help", "version"):
                out[(cmd, a.dest)] = a
    return out


def outputs() -> dict[tuple[str, str], str]:
    """(command, dest) → output kind of every :class:`Output` argument."""
    return {k: a.type.kind for k, a in arguments().items() if isinstance(a.type, Output)}


# ---- how each output is exercised: argv with {T} for the target -------------------------

ARGV: dict[tuple[str, str], tuple[str, ...]] = {
    ("simulate", "trace"): ("simulate", "{S}", "--controller", "stabc", "--trace", "{T}"),
    ("simulate", "plot"): ("simulate", "{S}", "--controller", "stabc", "--plot", "{T}"),
    ("limit", "out"): ("limit", "{S}", "--out", "{T}"),
    ("limit", "results"): ("limit", "{S}", "--results", "{T}"),
    ("tune", "results"): ("tune", "{S}", "--results", "{T}", "--quiet"),
    ("tune", "storage"): ("tune", "{S}", "--storage", "sqlite:///{T}", "--results", "tuned",
                          "--quiet"),
    ("export", "out"): ("export", "{R}", "--controller", "stabc", "--out", "{T}"),
    ("verify", "build_dir"): ("verify", "{E}", "--samples", "50", "--build-dir", "{T}"),
    ("report", "out"): ("report", "{R}", "--format", "md", "--out", "{T}"),
    ("report", "results"): ("report", "{T}", "--format", "md", "--no-worst"),
    ("decide", "results"): ("decide", "{T}", "--no-worst"),
    ("worst", "results_dir"): ("worst", "{T}", "--controller", "stabc", "--popsize", "1",
                               "--maxiter", "1"),
    ("worst", "append"): ("worst", "{R}", "--controller", "stabc", "--popsize", "1",
                          "--maxiter", "1", "--append", "{T}"),
    ("sensitivity", "results_dir"): ("sensitivity", "{T}", "--controller", "stabc", "-n", "2"),
    ("identify", "out"): ("identify", "{S}", "{S}", "--out", "{T}"),
    ("excite", "out"): ("excite", "{S}", "--duration", "0.2", "--out", "{T}"),
}  # fmt: skip

#: Suffix of a file output (the command refuses other suffixes for its own reasons).
SUFFIX = {("simulate", "trace"): ".csv", ("simulate", "plot"): ".png", ("limit", "out"): ".json",
          ("worst", "append"): ".toml", ("tune", "storage"): ".db",
          ("excite", "out"): ".csv"}  # fmt: skip

#: The file a "results" output writes into RESULTS_DIR, and a root output under <root>/adv/.
OWN_FILE = {("report", "results"): "report.md", ("worst", "results_dir"): "worst_stabc.json",
            ("decide", "results"): "decision.json",
            ("sensitivity", "results_dir"): "sensitivity_stabc.csv",
            ("limit", "results"): "limit.json", ("tune", "results"): "trials.parquet"}  # fmt: skip

#: A file of the results or export directory that the command does not own, by suffix.
FOREIGN = {".csv": f"{R}/trials.csv", ".png": f"{R}/front.png", ".json": f"{R}/study.json",
           ".toml": f"{R}/study.json", ".db": f"{R}/study.json"}  # fmt: skip

#: Outputs whose checks live on another branch (the case is xfail here until it merges).
OWNER: dict[tuple[str, str], str] = {}

PRECIOUS = "precious\n"


@dataclass(frozen=True)
class Target:
    """One hostile target: ``make(ws, key)`` builds it and returns the path for ``{T}``."""

    name: str
    make: Callable[[Path, tuple[str, str]], str]


def _precious(ws: Path, rel: str) -> Path:
    p = ws / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(PRECIOUS)
    return p


def _cleared(ws: Path, rel: str) -> Path:
    """``ws / rel`` with its folder made and whatever was there removed."""
    p = ws / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.exists() or p.is_symlink():
        (shutil.rmtree if p.is_dir() and not p.is_symlink() else os.unlink)(p)
    return p


def _link(ws: Path, rel: str, to: Path) -> str:
    p = _cleared(ws, rel)
    p.symlink_to(to)
    return str(p)


def _fifo(ws: Path, rel: str) -> str:
    p = _cleared(ws, rel)
    os.mkfifo(p)
    return str(p)


def _read_only(ws: Path, rel: str) -> str:
    p = _precious(ws, rel) if not (ws / rel).exists() else ws / rel
    p.chmod(0o555 if p.is_dir() else 0o444)
    return str(p)


def _dir(ws: Path, rel: str) -> str:
    p = ws / rel
    if p.exists() or p.is_symlink():
        os.unlink(p)
    p.mkdir(parents=True)
    (p / "keep.txt").write_text(PRECIOUS)
    return str(p)


def _file_targets(suffix: str) -> list[Target]:
    """Hostile targets for an output that is a file with ``suffix``."""
    s = suffix
    return [
        Target("symlink", lambda ws, k: _link(ws, f"out{s}", _precious(ws, f"elsewhere/x{s}"))),
        Target("dangling-symlink", lambda ws, k: _link(ws, f"out{s}", ws / f"elsewhere/new{s}")),
        Target("symlinked-folder", lambda ws, k: str(
            Path(_link(ws, "linked", _precious(ws, "elsewhere/k").parent)) / f"out{s}")),
        Target("in-new-dir-of-symlinked-folder", lambda ws, k: str(
            Path(_link(ws, "linked", _precious(ws, "elsewhere/k").parent)) / "sub" / f"o{s}")),
        Target("directory", lambda ws, k: _dir(ws, f"out{s}")),
        Target("fifo", lambda ws, k: _fifo(ws, f"out{s}")),
        Target("read-only", lambda ws, k: _read_only(ws, f"out{s}")),
        Target("read-only-folder", lambda ws, k: str(Path(_read_only(ws, "rodir")) / f"o{s}")
               if _dir(ws, "rodir") else ""),
        Target("results-file", lambda ws, k: str(ws / FOREIGN[s])),
        Target("export-file", lambda ws, k: str(ws / E / f"extra{s}")),
    ]  # fmt: skip


def _dir_targets() -> list[Target]:
    """Hostile targets for an output that is a directory (created or written into)."""
    return [
        Target("symlink", lambda ws, k: _link(ws, "outdir", _precious(ws, "elsewhere/k").parent)),
        Target("dangling-symlink", lambda ws, k: _link(ws, "outdir", ws / "elsewhere/new")),
        Target("in-symlinked-folder", lambda ws, k: str(
            Path(_link(ws, "linked", _precious(ws, "elsewhere/k").parent)) / "new")),
        Target("file", lambda ws, k: str(_precious(ws, "outdir"))),
        Target("fifo", lambda ws, k: _fifo(ws, "outdir")),
        Target("read-only", lambda ws, k: _read_only(ws, "outdir") if _dir(ws, "outdir") else ""),
        Target("results-dir", lambda ws, k: _other_results(ws)),
        Target("export-dir", lambda ws, k: str(ws / E)),
        Target("in-export-dir", lambda ws, k: str(ws / E / "sub")),
    ]  # fmt: skip


def _other_results(ws: Path) -> str:
    """Another study's results directory (a copy of the workspace's)."""
    shutil.copytree(ws / R, ws / "results/other")
    return str(ws / "results/other")


def _root_targets(key: tuple[str, str]) -> list[Target]:
    """A results root: its ``<root>/adv`` and the file the command writes there, hostile."""
    own = OWN_FILE[key]

    def copy(ws: Path) -> Path:
        shutil.copytree(ws / R, ws / "root2/adv")
        return ws / "root2"

    def at_own(make: Callable[[Path, str], object]) -> Callable[[Path, tuple[str, str]], str]:
        return lambda ws, k: (make(ws, str(copy(ws).relative_to(ws) / "adv" / own)), "root2")[1]

    return [
        Target("symlink", lambda ws, k: _link(ws, "rootlink", copy(ws))),
        Target("name-symlink", lambda ws, k: (_link(ws, "root3/adv", ws / R), "root3")[1]),
        Target("name-file", lambda ws, k: (_precious(ws, "root3/adv"), "root3")[1]),
        Target("name-fifo", lambda ws, k: (_fifo(ws, "root3/adv"), "root3")[1]),
        Target("name-export-dir", lambda ws, k: (shutil.copytree(ws / E, ws / "root3/adv"),
                                                 "root3")[1]),
        Target("own-symlink", at_own(lambda ws, rel: _link(ws, rel, _precious(ws, "elsewhere/x")))),
        Target("own-directory", at_own(_dir)),
        Target("own-fifo", at_own(_fifo)),
        Target("own-read-only", at_own(_read_only)),
    ]  # fmt: skip


def _results_targets(key: tuple[str, str]) -> list[Target]:
    """RESULTS_DIR that a command writes its own file into: that file hostile, or the dir."""
    own = OWN_FILE[key]

    def at_own(make: Callable[[Path, str], object]) -> Callable[[Path, tuple[str, str]], str]:
        return lambda ws, k: (make(ws, f"{R}/{own}"), str(ws / R))[1]

    return [
        Target("own-symlink", at_own(lambda ws, rel: _link(ws, rel, _precious(ws, "elsewhere/x")))),
        Target("own-dangling-symlink", at_own(lambda ws, rel: _link(ws, rel, ws / "nowhere"))),
        Target("own-directory", at_own(_dir)),
        Target("own-fifo", at_own(_fifo)),
        Target("own-read-only", at_own(_read_only)),
        Target("dir-read-only", lambda ws, k: _read_only(ws, R)),
        Target("dir-symlink", lambda ws, k: _link(ws, "rlink", ws / R)),
    ]  # fmt: skip


def _edit_targets(suffix: str) -> list[Target]:
    """An existing file rewritten in place (``worst --append``): hostile or not loadable."""
    s = suffix
    return [
        *(t for t in _file_targets(s) if t.name not in ("dangling-symlink",)),
        Target("missing", lambda ws, k: str(ws / f"nope{s}")),
        Target("not-utf8", lambda ws, k: (
            (ws / f"c{s}").write_bytes((ws / "study.toml").read_bytes() + b"\n# \xff\xfe\n"),
            str(ws / f"c{s}"))[1]),
        Target("huge", lambda ws, k: (
            (ws / f"c{s}").write_text((ws / "study.toml").read_text() + "#" * (2 << 20) + "\n"),
            str(ws / f"c{s}"))[1]),
        Target("invalid-study", lambda ws, k: str(_precious(ws, f"c{s}"))),
    ]  # fmt: skip


def targets(key: tuple[str, str], kind: str) -> list[Target]:
    if kind == "file" or kind == "storage":
        return _file_targets(SUFFIX[key])
    if kind == "dir":
        return _dir_targets()
    if kind == "root":
        return _root_targets(key)
    if kind == "results":
        return _results_targets(key)
    if kind == "edit":
        return _edit_targets(SUFFIX[key])
    raise AssertionError(f"no targets for output kind {kind!r}")


def _cases() -> list[object]:
    out = []
    for key, kind in sorted(outputs().items()):
        for t in targets(key, kind):
            marks = []
            if key in OWNER:
                marks.append(pytest.mark.xfail(strict=False, reason=f"branch {OWNER[key]}"))
            out.append(pytest.param(key, t, id=f"{key[0]}-{key[1]}-{t.name}", marks=marks))
    return out


def _argv(key: tuple[str, str], ws: Path, target: str) -> list[str]:
    m = {"{S}": str(ws / "study.toml"), "{R}": str(ws / R), "{E}": str(ws / E)}
    return [m.get(a, a.replace("{T}", target)) for a in ARGV[key]]


@pytest.mark.parametrize(("key", "target"), _cases())
def test_output_refuses_hostile_target(
    key: tuple[str, str], target: Target, ws: Path, tally: Tally
) -> None:
    path = target.make(ws, key)
    argv = _argv(key, ws, path)
    try:
        res = run_case(argv, ws, "error", timeout=60.0)
    finally:  # let the tmp_path cleanup remove what the case made read-only
        for dirpath, dirnames, filenames in os.walk(ws):
            for n in [*dirnames, *filenames]:
                p = Path(dirpath) / n
                if not p.is_symlink() and p.exists():
                    p.chmod(p.stat().st_mode | 0o200)
    tally.add(res, OWNER.get(key))
    assert not res.problems, f"{argv}\n{res.describe()}"
    assert "error" in res.stderr, res.stderr


def test_every_argument_is_classified() -> None:
    """An argument is an Output (tried above, with argv) or listed as not one."""
    args = arguments()
    outs = outputs()
    unclassified = sorted(k for k in args if k not in outs and k not in NOT_OUTPUTS)
    assert not unclassified, f"classify these as Output(...) or in NOT_OUTPUTS: {unclassified}"
    assert not sorted(k for k in NOT_OUTPUTS if k not in args), "stale NOT_OUTPUTS entries"
    assert set(outs) == set(ARGV), "every output needs an argv in ARGV (and only outputs)"
    assert set(outs.values()) <= set(OUTPUT_KINDS)
    for key, kind in outs.items():
        assert targets(key, kind), key


def test_outputs_cover_every_writing_command() -> None:
    """Each command that writes a file has at least one output argument found here."""
    writers = {cmd for cmd, _ in outputs()}
    assert writers == {"simulate", "limit", "tune", "export", "verify", "report", "worst",
                       "sensitivity", "identify", "excite", "decide"}  # fmt: skip


@pytest.mark.parametrize(
    "argv",
    [
        ("limit", "{S}", "--out", "{S}"),  # the study file read, as the output
        ("limit", "{S}", "--out", "{G}"),  # a file that is not an input of limit: replaced
    ],
    ids=["limit-out-is-its-study", "limit-out-is-a-json-file"],
)
def test_an_input_is_never_an_output(argv: tuple[str, ...], ws: Path, tally: Tally) -> None:
    m = {"{S}": str(ws / "study.toml"), "{G}": str(ws / "gains.json")}
    args = [m.get(a, a) for a in argv]
    if args[-1] == m["{G}"]:  # not an input of limit: written (the policy refuses inputs only)
        res = run_case(args, ws, "ok", allow=("gains.json",), timeout=120.0)
        tally.add(res, None)
        assert not res.problems, res.describe()
        assert '"rms_error_deg"' in (ws / "gains.json").read_text()
        return
    res = run_case(args, ws, "error", timeout=60.0)
    tally.add(res, None)
    assert not res.problems, res.describe()
    assert "is an input of this command" in res.stderr, res.stderr
