"""The checks behind ``ehstune verify DIR``: is an export directory what the simulator tuned?

1. ``gains.json`` loads: schema, ranges, derived values and SHA-256
   (:mod:`ehstune.deploy.gainsfile`).
2. ``scenarios.parquet`` is the scenario set the gains file names (digest).
3. The C sources are byte-equal to a fresh generation from the validated ``gains.json``. If
   not, verify FAILs and builds nothing: code that is not what ehstune generates from the
   checked gains is never compiled or loaded (re-export it; a different ehstune or CasADi
   version that formats the code differently also fails here, by design).
4. The checked sources, copied into the build directory, compile with the strict flags,
   import nothing but libm and hold no writable data; only then is the library linked and
   loaded, and its ``EHS_GAINS_EXPORTED`` must equal the gains file bit for bit.

The ``sha256`` of the gains file is an unkeyed checksum: it detects accidental change, not a
deliberate edit (anyone can recompute it). With a signing key (``key``), the ``signature``
(HMAC-SHA256) is checked too; without one the report says "integrity only, not signed".
5. The objectives re-simulated on the scenario set equal the recorded ones.
6. One closed-loop trace of the simulator (the scenario of the set with the most saturation)
   is recorded by :mod:`ehstune.sim.closedloop`, whose metrics must equal ``run_batch``'s. Its
   TRUE plant signals (θ, ω, P1, P2 at t_k) and reference drive the compiled C code, through
   the C harness's own port of the rig's sensor models and delay line (SPEC §10), and the
   Python runtime (:mod:`ehstune.deploy.runtime`, through the kernel's sensor and delay
   steps, :mod:`ehstune.deploy.rig`). The measurements each computes, the commands (u, u_cmd,
   the delayed acting u) and the controller state must match the simulator's to
   |Δ| ≤ 1e-9·max(1, |·|) at every sample.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from ..analysis.flowbudget import ratios
from ..controllers import get
from ..errors import ConfigError
from ..fileio import FileWriteError, atomic_write_text, check_output_dir, ensure_dir
from ..sim.closedloop import record_closed_loop, record_columns, trace_metrics
from ..sim.kernel import R_REF, R_STATE, R_U, R_UCMD, R_X
from ..sim.metrics import METRIC_NAMES, aggregate
from ..sim.scenarios import ScenarioSet
from ..sim.simulation import Simulation, run_batch
from .codegen import LAW_PLANT, STRICT_FLAGS, c_comment_text, generate_sources, speed_alpha
from .exportdir import CONTENT_FILES, SCENARIOS_FILE, ExportError, load_scenarios
from .gainsfile import GAINS_FILE, GainsFile, GainsFileError, load_gains_file, signature_ok
from .native import BuildError, NativeController, ObjectsRejected
from .rig import RigModel
from .runtime import Controller

#: |u_other − u_sim| ≤ COMMAND_RTOL·max(1, |u_sim|) at every sample (the issue's tolerance).
COMMAND_RTOL = 1e-9
#: Relative tolerance of re-simulated objectives and of the recorder against run_batch.
METRIC_RTOL = 1e-9
DEFAULT_SAMPLES = 20_000

Status = Literal["PASS", "FAIL", "SKIP"]


class Check(NamedTuple):
    name: str
    status: Status
    detail: str


class VerifyReport(NamedTuple):
    """All checks of one export directory."""

    path: Path
    checks: list[Check]

    @property
    def ok(self) -> bool:
        return all(c.status != "FAIL" for c in self.checks)

    def to_text(self) -> str:
        lines = [f"verify {self.path}"]
        lines += [f"  {c.status:<4}  {c.name:<15} {c.detail}" for c in self.checks]
        n_fail = sum(c.status == "FAIL" for c in self.checks)
        verdict = "PASS" if self.ok else f"FAIL ({n_fail} of {len(self.checks)} checks failed)"
        lines.append(f"result: {verdict}")
        return "\n".join(lines)


def _rel(a: float | None, b: float | None) -> float:
    """Relative difference of two metrics (``None``/inf = diverged); inf when only one is."""
    fa = math.inf if a is None else a
    fb = math.inf if b is None else b
    if math.isinf(fa) or math.isinf(fb):
        return 0.0 if fa == fb else math.inf
    return abs(fa - fb) / max(abs(fa), abs(fb), 1e-300)


def _scaled(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b)), initial=0.0))


def rig_inputs(trace: np.ndarray, controller: str) -> np.ndarray:
    """The true θ, ω, P1, P2 at t_k and the reference of a recorded trace, (n, 8)."""
    cols = record_columns(controller)
    true = [cols.index(n) for n in ("theta_true", "omega_true", "p1_true", "p2_true")]
    return trace[:, [*true, *range(R_REF, R_REF + 4)]]


def _command_errors(sim_trace: np.ndarray, out: np.ndarray, controller: str) -> dict[str, float]:
    """Max scaled differences between the simulator's trace
    (:func:`ehstune.sim.closedloop.record_columns`) and a rig replay ``out``
    (:meth:`ehstune.deploy.native.NativeController.run_rig` layout) of u, u_cmd, each state
    variable (after each step), the acting command and the measurements."""
    nz = len(get(controller).state_names)
    errs = {
        "u": _scaled(out[:, 0], sim_trace[:, R_U]),
        "u_cmd": _scaled(out[:, 1], sim_trace[:, R_UCMD]),
    }
    for j in range(nz):  # state used at k+1 = state after step k
        errs[f"state[{j}]"] = _scaled(out[:-1, 4 + j], sim_trace[1:, R_STATE + j])
    u_act = record_columns(controller).index("u_act")
    errs["u_act"] = _scaled(out[:, 4 + nz], sim_trace[:, u_act])
    errs["measured"] = _scaled(out[:, 5 + nz : 9 + nz], sim_trace[:, R_X : R_X + 4])
    return errs


def compare_replay(
    name: str, sim_trace: np.ndarray, out: np.ndarray, what: str, controller: str
) -> Check:
    errs = _command_errors(sim_trace, out, controller)
    ok = bool(np.isfinite(out).all()) and max(errs.values()) <= COMMAND_RTOL
    state = get(controller).state_names
    shown = [f"u {errs['u']:.3g}", f"u_cmd {errs['u_cmd']:.3g}"]
    shown += [f"{z} {errs[f'state[{j}]']:.3g}" for j, z in enumerate(state)]
    shown += [f"acting u {errs['u_act']:.3g}", f"measured {errs['measured']:.3g}"]
    return Check(
        name,
        "PASS" if ok else "FAIL",
        f"{what}: max |Δ|/max(1,|·|) {', '.join(shown)} (tol {COMMAND_RTOL:g})",
    )


def rig_description(rig: RigModel) -> str:
    """The sensor models and delay a replay applies, in a few words."""
    s = rig.sensors
    parts = []
    if s.encoder_resolution > 0.0:
        parts.append(f"encoder {s.encoder_resolution:.4g} rad")
    if s.speed == "difference":
        parts.append(f"speed by difference ({s.speed_filter_hz:g} Hz)")
    noise = [
        n for n, v in (("θ", s.theta_noise), ("ω", s.omega_noise), ("P", s.pressure_noise))
        if v > 0.0 and not (n == "ω" and s.speed == "difference")
    ]  # fmt: skip
    if noise:
        parts.append(f"noise on {'/'.join(noise)}")
    if rig.delay:
        parts.append(f"delay {rig.delay}")
    return ", ".join(parts) if parts else "exact sensors, no delay"


def _trace_scenario(metrics: np.ndarray) -> int:
    """Scenario with the largest saturation share (then peak command); finite ones first."""
    sat, peak = metrics[:, 3], metrics[:, 4]
    finite = np.isfinite(sat)
    if not finite.any():
        return 0
    key = np.where(finite, sat, -1.0) * 1e6 + np.where(finite, np.minimum(peak, 1e5), 0.0)
    return int(np.argmax(key))


def _check_objectives(gf: GainsFile, scen: ScenarioSet) -> tuple[Check, np.ndarray]:
    ev = gf.evaluation
    res = run_batch(
        gf.plant, [gf.law_gains()], scen, ev.simulation, ev.reference,
        sensors=ev.sensor_model(), hf_cutoff_hz=ev.cutoff_hz(), governor=gf.governor,
    )  # fmt: skip
    m = res.metrics[0]
    if ev.untrackable == "exclude":  # the scenarios the objectives counted at export
        m = m[ratios(gf.plant, ev.reference, scen, ev.simulation.duration) <= 1.0]
    agg = aggregate(m.T, ev.aggregate)
    vals = gf.objectives.values
    worst = max(_rel(float(agg[j]), vals[n]) for j, n in enumerate(METRIC_NAMES) if n in vals)
    ok = worst <= METRIC_RTOL and bool(res.diverged[0].any()) == gf.objectives.diverged
    detail = (
        f"re-simulated {len(scen)} scenarios ({ev.aggregate}): max rel. difference "
        f"{worst:.3g} from gains.json (tol {METRIC_RTOL:g})"
    )
    return Check("objectives", "PASS" if ok else "FAIL", detail), res.metrics[0]


def _check_recorder(gf: GainsFile, scen: ScenarioSet, i: int, n: int) -> tuple[Check, np.ndarray]:
    sim = gf.evaluation.simulation
    grid = Simulation(
        duration=n * sim.sample_time,
        sample_time=sim.sample_time,
        substeps=sim.substeps,
        t_skip=sim.t_skip if sim.t_skip < n * sim.sample_time else 0.0,
    )
    gains, ref = gf.law_gains(), gf.evaluation.reference
    sens, f_c = gf.evaluation.sensor_model(), gf.evaluation.cutoff_hz()
    gov = gf.governor
    trace, diverged = record_closed_loop(
        gf.plant, gains, scen, i, grid, ref, None, sens, f_c, gov
    )  # fmt: skip
    one = scen.subset([i])
    batch = run_batch(
        gf.plant, [gains], one, grid, ref, sensors=sens, hf_cutoff_hz=f_c, governor=gov
    )  # fmt: skip
    if diverged or batch.diverged[0, 0]:
        same = diverged == bool(batch.diverged[0, 0])
        return Check(
            "recorder",
            "PASS" if same else "FAIL",
            f"scenario {i} diverges after {trace.shape[0]} samples"
            + (" in both the recorder and run_batch" if same else " in only one of them"),
        ), trace
    m = trace_metrics(trace, grid, gf.plant.u_max, f_c)
    worst = max(_rel(m[k], float(batch.metrics[0, 0, j])) for j, k in enumerate(METRIC_NAMES))
    return Check(
        "recorder",
        "PASS" if worst <= METRIC_RTOL else "FAIL",
        f"closed-loop recorder vs run_batch on scenario {i}, {trace.shape[0]} samples: "
        f"max rel. metric difference {worst:.3g}",
    ), trace


def _source_check(gf: GainsFile, path: Path) -> tuple[Check, dict[str, str] | None]:
    """The sources check, and the checked sources (name → text) when they pass."""
    fresh = generate_sources(gf)
    differ = []
    for name, text in fresh.items():
        f = path / name
        try:
            same = not f.is_symlink() and f.read_bytes() == text.encode("utf-8")
        except OSError:
            same = False
        if not same:
            differ.append(name)
    if differ:
        return Check(
            "sources",
            "FAIL",
            f"{', '.join(differ)} differ from a fresh generation from gains.json: not built "
            "(re-export to regenerate them)",
        ), None
    return Check("sources", "PASS", "identical to a fresh generation from gains.json"), fresh


def _signature_check(gf: GainsFile, key: bytes | None) -> Check | None:
    if key is None:
        return None
    if gf.signature is None:
        return Check("signature", "FAIL", "gains.json is not signed (no signature field)")
    if not signature_ok(gf, key):
        return Check("signature", "FAIL", "HMAC-SHA256 does not match the key: not sealed by it")
    return Check("signature", "PASS", "HMAC-SHA256 matches the given key")


def _build_root(build_dir: str | Path | None, tmp: str) -> Path:
    if build_dir is None:
        return Path(tmp)
    b = Path(build_dir)
    if b.is_symlink() or (b.exists() and not b.is_dir()):
        raise ConfigError("build_dir", f"{b} exists and is not a directory")
    try:
        return ensure_dir(check_output_dir(b, what="verify --build-dir"))
    except FileWriteError as err:
        raise ConfigError("build_dir", str(err)) from None


def _native_checks(
    gf: GainsFile, sources: dict[str, str], build: Path, checks: list[Check]
) -> NativeController | None:
    """Build the checked ``sources`` in ``build``; load the library only if nm accepts it."""
    src = build / "src"
    ensure_dir(src)
    for name, text in sources.items():
        atomic_write_text(src / name, text)
    try:
        native = NativeController(src, gf.controller, build)
    except ObjectsRejected as err:
        checks.append(Check("compile", "FAIL", f"{err}; the library was not loaded"))
        return None
    except BuildError as err:
        checks.append(Check("compile", "FAIL", str(err)))
        return None
    obj = native.objects
    imports = ", ".join(sorted(obj.undefined)) or "nothing"
    checks.append(Check("compile", "PASS", f"{' '.join(STRICT_FLAGS)} clean; imports {imports}"))
    header = native.exported_gains()
    want = {**gf.gains, "sample_time": gf.sample_time, "u_max": gf.plant.u_max}
    want.update({k: getattr(gf.plant, k) for k in LAW_PLANT})
    bad = [k for k, v in header.items() if v != want[k]]
    n_ok = f"EHS_GAINS_EXPORTED = gains.json ({len(header)} values, bit for bit)"
    alpha, speed = speed_alpha(gf), native.speed_constants()
    if alpha is not None:
        want_speed = (alpha, gf.evaluation.sensor_model().speed_filter_hz)
        if speed != want_speed:
            bad.append("EHS_SPEED_ALPHA/EHS_SPEED_FILTER_HZ")
        n_ok += "; EHS_SPEED_ALPHA = the simulator's speed filter"
    elif speed is not None:
        bad.append("a speed estimator the study does not use")
    bad_s = f"EHS_GAINS_EXPORTED differs from gains.json: {', '.join(bad)}"
    checks.append(Check("header gains", "FAIL" if bad else "PASS", bad_s if bad else n_ok))
    return native


def verify_export(
    path: str | Path,
    n_samples: int = DEFAULT_SAMPLES,
    build_dir: str | Path | None = None,
    key: bytes | None = None,
) -> VerifyReport:
    """Run every check on the export directory ``path`` (see the module docstring)."""
    p = Path(path)
    if not p.is_dir():
        raise ConfigError("", "not an export directory", str(p))
    if n_samples < 2:
        raise ConfigError("n_samples", "must be >= 2")
    checks: list[Check] = []
    report = VerifyReport(p, checks)
    missing = [n for n in CONTENT_FILES if not (p / n).is_file()]
    if missing:
        checks.append(Check("files", "FAIL", f"missing: {', '.join(missing)}"))
        if GAINS_FILE in missing:
            return report
    try:
        gf = load_gains_file(p / GAINS_FILE)
    except GainsFileError as err:
        checks.append(Check("gains file", "FAIL", err.message if err.key == "" else str(err)))
        return report
    pv = gf.provenance
    origin = f"study {pv.study}, trial {pv.trial}" if pv.trial is not None else "no study"
    if key is not None:
        seal = "keyed seal checked below"
    elif gf.signature is not None:
        seal = "integrity only: signed, but no key given to check the signature"
    else:
        seal = "integrity only, not signed"
    checks.append(
        Check(
            "gains file",
            "PASS",
            f"sha256 {gf.sha256[:12]}… ok ({seal}); {gf.controller}, {c_comment_text(origin)}",
        )
    )
    sig = _signature_check(gf, key)
    if sig is not None:
        checks.append(sig)
    if missing:
        return report
    try:
        scen = load_scenarios(p / SCENARIOS_FILE, pv.seed)
    except ExportError as err:
        checks.append(Check("scenario set", "FAIL", str(err)))
        return report
    if scen.digest() != pv.scenario_digest or len(scen) != gf.evaluation.n_scenarios:
        checks.append(Check("scenario set", "FAIL", "does not match gains.json's digest"))
        return report
    checks.append(Check("scenario set", "PASS", f"{len(scen)} scenarios, digest matches"))
    src_check, sources = _source_check(gf, p)
    checks.append(src_check)
    with tempfile.TemporaryDirectory(prefix="ehstune-verify-") as tmp:
        native: NativeController | None = None
        if sources is None:
            checks.append(Check("compile", "SKIP", "not built: the sources failed their check"))
        else:
            native = _native_checks(gf, sources, _build_root(build_dir, tmp), checks)
        obj_check, metrics = _check_objectives(gf, scen)
        checks.append(obj_check)
        i = _trace_scenario(metrics)
        rec_check, trace = _check_recorder(gf, scen, i, min(n_samples, gf.simulation().n_steps))
        checks.append(rec_check)
        uc = trace[:, R_UCMD]
        n_sat = int(np.count_nonzero(np.abs(uc) > gf.plant.u_max))
        n_sign = int(np.count_nonzero(np.diff(np.sign(uc)) != 0))
        what = (
            f"{trace.shape[0]} samples of scenario {i} "
            f"({n_sat} saturated, {n_sign} sign changes of N)"
        )
        rig = RigModel.of_scenario(gf, scen, i)
        truth = rig_inputs(trace, gf.controller)
        what += f", true plant signals through {rig_description(rig)}"
        if native is not None:
            out = native.run_rig(truth, rig)
            checks.append(compare_replay("C code", trace, out, what, gf.controller))
        else:
            checks.append(Check("C code", "SKIP", "no library was built or loaded"))
        out = Controller(gf).run_rig(truth, rig)
        checks.append(compare_replay("Python runtime", trace, out, what, gf.controller))
    return report
