"""The study-file reference (docs/study-file.md) lists exactly the keys the code accepts."""

from __future__ import annotations

import re
import types
import typing
from pathlib import Path

from pydantic import BaseModel

from ehstune.controllers import get, names
from ehstune.sim.governor import SEARCHABLE as GOV_SEARCHABLE
from ehstune.sim.reference import Component
from ehstune.sim.scenarios import FixedScenario
from ehstune.study import Study

UNIONS = (typing.Union, types.UnionType)
DOC = Path(__file__).resolve().parents[1] / "docs" / "study-file.md"
_HEADING = re.compile(r"^#{2,3} `\[{1,2}([a-z_.<>]+)\]{1,2}`")
_ROW = re.compile(r"^\| `([A-Za-z_0-9]+)` \|")


def documented() -> dict[str, set[str]]:
    """Section ('study', 'uncertainty.fixed', 'search.stabc', ...) → keys in its table."""
    out: dict[str, set[str]] = {}
    section = None
    for line in DOC.read_text(encoding="utf-8").splitlines():
        if m := _HEADING.match(line):
            section = m.group(1)
            out.setdefault(section, set())
        elif section and (m := _ROW.match(line)):
            out[section].add(m.group(1))
    return out


def _keys(model: type[BaseModel]) -> set[str]:
    return {f.alias or n for n, f in model.model_fields.items()}


def accepted() -> dict[str, set[str]]:
    """The same mapping from the validating models and the controller registry."""
    out: dict[str, set[str]] = {}
    for name, f in Study.model_fields.items():
        if name == "search":
            continue
        ann = f.annotation
        members = typing.get_args(ann) if typing.get_origin(ann) in UNIONS else (ann,)
        assert all(isinstance(m, type) and issubclass(m, BaseModel) for m in members), name
        out[name] = set().union(*(_keys(m) for m in members))  # a union: every kind's keys
    out["uncertainty.fixed"] = _keys(FixedScenario)
    out["reference.components"] = _keys(Component)
    out["search.governor"] = set(GOV_SEARCHABLE)
    for c in names():
        spec = get(c)
        out[f"search.{c}"] = {g.name for g in spec.gains} | {o.name for o in spec.options}
    return out


def test_every_accepted_key_is_documented_and_nothing_else() -> None:
    doc, code = documented(), accepted()
    doc.pop("search.<controller>", None)  # the generic heading above the per-controller tables
    assert set(doc) == set(code), "sections differ"
    for section, keys in code.items():
        missing, extra = keys - doc[section], doc[section] - keys
        assert not missing and not extra, f"[{section}]: undocumented {missing}, unknown {extra}"


def test_documented_numeric_defaults_match_the_code() -> None:
    """The default column of [simulation] and [reference] is the models' default."""
    from ehstune.sim.reference import SineReference
    from ehstune.sim.simulation import Simulation

    lines = DOC.read_text(encoding="utf-8").splitlines()
    for model in (Simulation(), SineReference()):
        for key, value in model.model_dump().items():
            if isinstance(value, str):
                continue
            row = next(ln for ln in lines if ln.startswith(f"| `{key}` |"))
            assert float(row.split("|")[3]) == value, key


def test_the_checker_sees_a_missing_key() -> None:
    doc = documented()
    doc["simulation"].discard("substeps")
    assert doc["simulation"] != accepted()["simulation"]
