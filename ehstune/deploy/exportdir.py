"""The export directory: pick the gains, evaluate them, seal ``gains.json``, generate the C code.

An export directory holds ``gains.json`` (:mod:`ehstune.deploy.gainsfile`),
``scenarios.parquet`` (the scenario set the objectives were computed on,
:meth:`ScenarioSet.to_frame`; its digest is in the checksummed gains file), the C99 files of
:mod:`ehstune.deploy.codegen` and, written last, the manifest ``ehstune-export.json``
(:mod:`ehstune.deploy.manifest`). It is built in a temporary sibling directory and renamed into
place, so an export appears whole or not at all. ``force`` replaces only an earlier export
recognised by its manifest, never anything else.

Two sources:

- a results directory (:mod:`ehstune.tune.results`) and one trial of a controller (``--pick``;
  by default ``decided``: the point of a current ``decision.json``, :mod:`ehstune.decide`,
  and the ``[report]`` rule's recommended point when there is none or it is another
  controller's). The objectives are re-simulated on the study's scenario set and must
  reproduce the trial's stored metrics; the margins are recomputed with the study's stored bounds.
- a gains file without a study: flat ``{name: value}`` JSON or ``paper`` (evaluated on the
  scenario set of ``study``, by default the default study: 16 Sobol scenarios, seed 0, 10 s),
  or an exported ``gains.json``, whose content is kept unchanged (re-export regenerates the
  code; the new gains file is byte-identical).
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .. import __version__
from ..analysis.flowbudget import counted
from ..analysis.stability import SIMULATION_ONLY, PerturbationBounds, check_all, estimate_bounds
from ..controllers import Gains, g_floor, get
from ..errors import ConfigError
from ..fileio import FileWriteError, atomic_path, atomic_write_text, ensure_dir
from ..gainsio import check_options, resolve_gains
from ..inputfiles import read_json
from ..sim.governor import Governor
from ..sim.metrics import METRIC_NAMES, aggregate
from ..sim.scenarios import ScenarioSet
from ..sim.simulation import run_batch
from ..study import Study, parse_study
from ..tune.recommended import trial_governor
from ..tune.records import study_name
from ..tune.results import _git_commit, load_results
from ..tune.resultsfiles import ResultsError, read_scenarios
from .codegen import C_FILES, write_sources
from .gainsfile import (
    GAINS_FILE,
    SCHEMA_VERSION,
    GainsFile,
    check_seal,
    gains_table,
    load_gains_file,
    make_gains_file,
    sign_gains_file,
    write_gains_file,
)
from .manifest import MANIFEST_FILE, ExportError, check_replaceable, manifest_text
from .pick import decided_point, parse_pick, pick_point

SCENARIOS_FILE = "scenarios.parquet"
#: The files of an export besides its manifest; EXPORT_FILES adds the manifest (written last).
CONTENT_FILES: tuple[str, ...] = (GAINS_FILE, SCENARIOS_FILE, *C_FILES)
EXPORT_FILES: tuple[str, ...] = (*CONTENT_FILES, MANIFEST_FILE)
#: Relative tolerance between a trial's stored metrics and their re-simulation at export.
REPRODUCE_RTOL = 1e-9


@dataclass(frozen=True)
class ExportSummary:
    """What an export wrote."""

    out: Path
    gains_file: GainsFile
    files: list[Path]

    def to_text(self) -> str:
        gf, pv = self.gains_file, self.gains_file.provenance
        src = f"study {pv.study}, trial {pv.trial}" if pv.trial is not None else "no study"
        lines = [f"exported {gf.controller} gains ({src}) to {self.out}/:"]
        lines += [f"  {p.name}" for p in self.files]
        vals = gf.objectives.values
        shown = ", ".join(f"{k}={'diverged' if v is None else f'{v:.4g}'}" for k, v in vals.items())
        only = ", the trackable ones only" if gf.evaluation.untrackable else ""
        lines.append(f"objectives ({gf.evaluation.aggregate} over {gf.evaluation.n_scenarios}"
                     f" scenarios{only}): {shown}")  # fmt: skip
        if gf.stability.margins:
            lines.append("margins: " + ", ".join(
                f"{k} {'ok' if m.ok else 'FAILS'}" for k, m in gf.stability.margins.items()
            ))  # fmt: skip
        lines.append(f"sha256 {gf.sha256}")
        lines.append(
            "signed: HMAC-SHA256 (signature)"
            if gf.signature
            else "not signed: the sha256 is an integrity checksum only (--key-file to sign)"
        )
        lines.append(f"check it with: ehstune verify {self.out}")
        return "\n".join(lines)


def evaluate_gains(
    study: Study, gains: Gains, scenarios: ScenarioSet, governor: Governor | None = None
) -> tuple[dict[str, float | None], bool]:
    """Aggregated metrics of ``gains`` (behind ``governor``, default the study's) over
    ``scenarios`` (``None`` when diverged), over the scenarios the tuning objective counts."""
    res = run_batch(
        study.plant, [gains], scenarios, study.simulation, study.reference,
        sensors=study.sensors, hf_cutoff_hz=study.objectives.hf_cutoff_hz,
        governor=study.governor if governor is None else governor,
    )  # fmt: skip
    keep = counted(study, scenarios)  # the tuning objective's scenarios
    m = res.metrics[0] if keep is None else res.metrics[0][keep]
    agg = aggregate(m.T, study.objectives.aggregate)
    vals = {
        n: (float(agg[j]) if math.isfinite(agg[j]) else None) for j, n in enumerate(METRIC_NAMES)
    }
    return vals, bool(res.diverged[0].any())


def stability_at_export(
    controller: str, gains: Gains, bounds: PerturbationBounds
) -> dict[str, Any]:
    """The ``stability`` section: the bounds and every check of ``ehstune.analysis.stability``
    (a controller without checks: no margins, and the note says so)."""
    checks = check_all(controller, gains, bounds)
    if not checks:
        return {"bounds": bounds.to_dict(), "margins": None, "note": SIMULATION_ONLY}
    margins = {
        k: {
            "margin": float(c.margin) if math.isfinite(c.margin) else None,
            "ok": bool(c.ok),
            "detail": c.detail,
        }
        for k, c in checks.items()
    }
    return {"bounds": bounds.to_dict(), "margins": margins, "note": ""}


def _seal(
    study: Study,
    controller: str,
    gains: Gains,
    scenarios: ScenarioSet,
    stability: dict[str, Any],
    provenance: dict[str, Any],
    values: dict[str, float | None],
    diverged: bool,
    governor: Governor | None = None,
) -> GainsFile:
    plant = study.plant
    gov = study.governor if governor is None else governor
    return make_gains_file(
        **({"governor": gov} if gov.on else {}),
        schema_version=SCHEMA_VERSION,
        controller=controller,
        options=gains.options(),
        gains=gains_table(gains),
        sample_time=study.simulation.sample_time,
        plant=plant,
        g_floor=g_floor(plant),
        evaluation={
            "simulation": study.simulation,
            "reference": study.reference,
            "aggregate": study.objectives.aggregate,
            "n_scenarios": len(scenarios),
            **(
                {"sensors": study.sensors, "hf_cutoff_hz": study.objectives.hf_cutoff_hz}
                if study.sensors.active
                or study.sensors.delay_samples
                or study.objectives.hf_cutoff_hz != 50.0
                else {}
            ),
            **({"untrackable": "exclude"} if study.objectives.untrackable == "exclude" else {}),
        },
        objectives={"names": list(study.objectives.names), "values": values, "diverged": diverged},
        stability=stability,
        provenance={
            **provenance,
            "seed": scenarios.seed,
            "scenario_digest": scenarios.digest(),
            "ehstune_version": __version__,
            "git_commit": _git_commit(),
            "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        },
    )


def _check_out(out: Path, force: bool, protected: tuple[Path, ...] = ()) -> tuple[str, ...]:
    """The files an export to ``out`` replaces (see :func:`manifest.check_replaceable`)."""
    return check_replaceable(out, CONTENT_FILES, force, protected)


def write_export(
    gf: GainsFile,
    scenarios: ScenarioSet,
    out: str | Path,
    force: bool = False,
    protected: tuple[Path, ...] = (),
) -> list[Path]:
    """Write the export directory ``out`` atomically; returns the files in it.

    The directory is built as a temporary sibling and renamed into place. An existing
    ``out`` is replaced only with ``force`` and only if it is an ehstune export
    (:mod:`ehstune.deploy.manifest`); exactly its export files are then deleted, nothing else.
    ``protected`` are the export's inputs, which ``out`` must not be or contain.
    """
    out = Path(out)
    _check_out(out, force, protected)
    if scenarios.digest() != gf.provenance.scenario_digest:
        raise ExportError("the scenario set does not match provenance.scenario_digest")
    ensure_dir(out.parent)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    except OSError as err:
        raise ExportError(f"cannot write into {out.parent}: {err.strerror}") from None
    try:
        write_gains_file(gf, tmp / GAINS_FILE)
        with atomic_path(tmp / SCENARIOS_FILE) as part:
            scenarios.to_frame().to_parquet(part)
        write_sources(gf, tmp)
        atomic_write_text(tmp / MANIFEST_FILE, manifest_text(tmp, CONTENT_FILES))
        os.chmod(tmp, 0o777 & ~_umask())
        replaced = _check_out(out, force, protected)  # again: the export took a while
        old = None
        if out.exists():
            old = out.with_name(f".{out.name}.old-{tmp.name.rsplit('.', 1)[-1]}")
            out.rename(old)
        tmp.rename(out)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ExportError(f"cannot write the export {out}: {err.strerror or err}") from None
    except FileWriteError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ExportError(f"cannot write the export {out}: {err.reason}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        _remove_export(old, replaced)
    return [out / n for n in EXPORT_FILES]


def _umask() -> int:
    """The process umask, read without changing it (Linux); 0o022 where unknown."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022


def _remove_export(old: Path, files: tuple[str, ...]) -> None:
    """Delete exactly ``files`` of the replaced export ``old``, then the directory if empty."""
    for name in files:
        try:
            (old / name).unlink()
        except OSError:
            pass
    try:
        old.rmdir()
    except OSError:
        pass  # something appeared in it meanwhile: keep it rather than delete it


def load_scenarios(path: str | Path, seed: int = 0) -> ScenarioSet:
    """The scenario set stored beside a gains file (``scenarios.parquet``)."""
    p = Path(path)
    try:
        return read_scenarios(p, seed)
    except ResultsError as err:
        raise ExportError(f"cannot read the scenario set: {err}") from None


def export_from_results(
    results_dir: str | Path,
    controller: str | None,
    out: str | Path,
    pick: str = "decided",
    force: bool = False,
    key: bytes | None = None,
) -> ExportSummary:
    """Export one trial of ``controller`` from a finished study's results directory.

    With ``key`` the gains file is also sealed with HMAC-SHA256 (``signature``).
    """
    inputs = (Path(results_dir),)
    _check_out(Path(out), force, inputs)
    res = load_results(results_dir)
    parse_pick(pick)
    if pick == "decided":
        controller, pick = decided_point(res, controller)
    if controller is None:
        raise ExportError("--controller is required with --pick " + pick)
    if controller not in res.study.study.controllers:
        raise ExportError(f"{res.path}: the study did not tune {controller}")
    number, rep = pick_point(res, controller, pick)
    rows = res.controller_trials(controller, rep)
    rows = rows[rows["trial"] == number]
    at = f" (replicate {rep})" if rep else ""
    if rows.empty:
        raise ExportError(f"{res.path}: {controller} has no trial {number}{at}")
    row = rows.iloc[0]
    if row["state"] != "COMPLETE" or bool(row["diverged"]):
        why = "diverged" if bool(row["diverged"]) else f"is {row['state']}"
        raise ExportError(
            f"{res.path}: {controller} trial {number}{at} {why}; refusing to export it"
        )
    spec = get(controller)
    gains = spec.make_gains(
        {n: float(row[n]) for n in spec.gain_names}, res.study.options(controller)
    )
    if res.meta.get("scenario_digest") not in (None, res.scenarios.digest()):
        raise ExportError(f"{res.path}: scenarios.parquet does not match study.json's digest")
    gov = trial_governor(res.study, row)
    values, diverged = evaluate_gains(res.study, gains, res.scenarios, gov)
    for name, v in values.items():
        stored = float(row[name])
        same = (v is None and math.isinf(stored)) or (
            v is not None and math.isclose(v, stored, rel_tol=REPRODUCE_RTOL, abs_tol=1e-300)
        )
        if not same:
            raise ExportError(
                f"{res.path}: {controller} trial {number}{at}: {name} re-simulates to {v!r}, "
                f"stored {stored!r} (results from another code version or scenario set?)"
            )
    prov = {
        "study": res.study.name,
        "controller_study": study_name(res.study, controller, rep),
        "trial": number,
    }
    bounds = res.meta.get("bounds")
    stab = (
        stability_at_export(controller, gains, PerturbationBounds.from_dict(bounds))
        if bounds
        else {"bounds": None, "margins": None, "note": "study.json holds no stability bounds"}
    )
    gf = _sign(
        _seal(res.study, controller, gains, res.scenarios, stab, prov, values, diverged, gov),
        key,
    )
    return ExportSummary(Path(out), gf, write_export(gf, res.scenarios, out, force, inputs))


def default_study() -> Study:
    """The evaluation context of gains exported without a study: all defaults, seed 0."""
    return parse_study({"study": {"name": "default"}})


def export_from_gains(
    source: str | Path,
    controller: str,
    out: str | Path,
    study: Study | None = None,
    options: dict[str, str] | None = None,
    force: bool = False,
    key: bytes | None = None,
) -> ExportSummary:
    """Export gains given without a results directory (see the module docstring).

    With ``key`` the gains file is (re-)sealed with HMAC-SHA256 (``signature``); an exported
    gains file is first checked: its checksum, and with ``key`` its signature, which must be
    ``key``'s (:func:`~ehstune.deploy.gainsfile.check_seal`), before anything else.
    """
    src = Path(str(source))
    inputs: tuple[Path, ...] = (src,) if str(source) != "paper" else ()
    if str(source) != "paper" and src.is_file() and _is_exported(src):
        gf = load_gains_file(src)
        check_seal(gf, key, str(src))
        _check_out(Path(out), force, inputs)
        if study is not None or options is not None:
            raise ConfigError("source", "an exported gains file carries its own study context")
        if gf.controller != controller:
            raise ConfigError("controller", f"{src} holds {gf.controller} gains, not {controller}")
        scen = load_scenarios(src.parent / SCENARIOS_FILE, gf.provenance.seed)
        inputs = (src, src.parent / SCENARIOS_FILE)
        gf = _sign(gf, key)
        return ExportSummary(Path(out), gf, write_export(gf, scen, out, force, inputs))
    _check_out(Path(out), force, inputs)
    ctx = study or default_study()
    if options is not None:
        check_options(controller, options)
    gains = resolve_gains(
        controller, str(source), (), {**ctx.options(controller), **(options or {})}
    )
    scen = ctx.scenario_set()
    bounds = estimate_bounds(ctx.plant, ctx.reference, ctx.simulation, scen, ctx.stability)
    values, diverged = evaluate_gains(ctx, gains, scen)
    prov = {"study": study.name if study else None, "controller_study": None, "trial": None}
    stab = stability_at_export(controller, gains, bounds)
    gf = _sign(_seal(ctx, controller, gains, scen, stab, prov, values, diverged), key)
    return ExportSummary(Path(out), gf, write_export(gf, scen, out, force, inputs))


def _sign(gf: GainsFile, key: bytes | None) -> GainsFile:
    return gf if key is None else sign_gains_file(gf, key)


def _is_exported(path: Path) -> bool:
    """Whether ``path`` looks like an exported gains file (has a schema_version)."""
    try:
        data = read_json(path, "gains file")
    except ConfigError:
        return False
    return isinstance(data, dict) and "schema_version" in data
