"""The transfer gap: the ideal twin of a study with effects, and the report's table of it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import optuna
import pytest

from ehstune.errors import ConfigError
from ehstune.report.data import load_report_data
from ehstune.report.transfer import (
    LOOPS,
    FrontOnLoops,
    TransferGap,
    TransferRow,
    budgets,
    match,
    simulate_front,
)
from ehstune.report.transfer_blocks import transfer_blocks
from ehstune.sim.metrics import METRIC_NAMES, aggregate
from ehstune.sim.scenarios import EFFECT_FACTORS, EFFECT_NAMES
from ehstune.sim.simulation import run_batch
from ehstune.study import load_study, parse_study
from ehstune.tune.evaluation import metric_ceilings
from ehstune.tune.recommended import trial_gains
from ehstune.tune.results import IDEAL_DIR, load_results
from ehstune.tune.runner import TuneOptions, tune

STUDIES = Path(__file__).resolve().parents[1] / "studies"

TINY_FX = """
[study]
name = "tfx"
seed = 11
trials = {trials}
population = 4
controllers = ["stabc"]

[simulation]
duration = 0.3
t_skip = 0.05

[plant]
valve_order = 2

[sensors]
encoder_resolution = 4.848e-5
speed = "difference"
pressure_noise = 1e5

[uncertainty]
scenarios = 3
valve_bandwidth = [150.0, 250.0]
delay_samples = [0, 1]

[stability]
constraint = "off"

[report]
{report}
"""


def _write(tmp: Path, trials: int = 8, report: str = "") -> Path:
    p = tmp / "tfx.toml"
    p.write_text(TINY_FX.format(trials=trials, report=report), encoding="utf-8")
    return p


def _complete(url: str, name: str) -> int:
    """Evaluated trials (COMPLETE, and PRUNED: diverged) of study ``name``."""
    s = optuna.load_study(study_name=name, storage=url)
    done = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    return len(s.get_trials(deepcopy=False, states=done))


# ---- the "same study with effects off" transformation ------------------------------------


def test_without_effects_keeps_the_scenarios_and_turns_every_effect_off() -> None:
    hw = load_study(STUDIES / "hardware.toml")
    assert hw.has_effects and hw.tunes_twin
    twin = hw.without_effects()
    assert twin.name == "hardware-ideal" and not twin.has_effects and not twin.tunes_twin
    assert twin.plant.valve_order == 0 and not twin.sensors.active
    assert twin.sensors.delay_samples == 0 and not twin.sensors.noisy
    # same seed, controllers, objectives, budget and search ranges
    for key in ("seed", "trials", "population", "controllers", "sampler"):
        assert getattr(twin.study, key) == getattr(hw.study, key)
    assert twin.objectives == hw.objectives and twin.search == hw.search
    a, b = hw.scenario_set(), twin.scenario_set()
    assert len(a) == len(b) == 16
    for col in ("leakage_scale", "friction", "delta_f_before", "delta_f_after", "switch_time"):
        np.testing.assert_array_equal(getattr(a, col), getattr(b, col))
    np.testing.assert_array_equal(a.relative, b.relative)
    assert a.has_effects and not b.has_effects
    dflt = [EFFECT_FACTORS[n][0] for n in EFFECT_NAMES]
    np.testing.assert_array_equal(b.fx, np.tile(dflt, (16, 1)))
    assert b.digest() == a.without_effects().digest() != a.digest()
    # the workers rebuild the study from its dump: the same scenarios come back
    again = parse_study(twin.model_dump(mode="json", by_alias=True))
    assert again.scenario_set().digest() == b.digest() and not again.simulation.effects


def test_effects_false_in_a_file_turns_valve_and_sensors_off(tmp_path: Path) -> None:
    text = _write(tmp_path).read_text().replace("t_skip = 0.05", "t_skip = 0.05\neffects = false")
    p = tmp_path / "off.toml"
    p.write_text(text)
    st = load_study(p)
    assert st.plant.valve_order == 0 and not st.sensors.active and not st.has_effects
    assert not st.tunes_twin
    with_fx = load_study(_write(tmp_path))
    np.testing.assert_array_equal(
        st.scenario_set().leakage_scale, with_fx.scenario_set().leakage_scale
    )


def test_studies_without_effects_have_no_twin_and_keep_their_dump() -> None:
    q = load_study(STUDIES / "quickstart.toml")
    assert not q.has_effects and not q.tunes_twin
    d = q.model_dump(mode="json", by_alias=True)
    assert "effects" not in d["simulation"] and "transfer" not in d["report"]


def test_transfer_false_and_long_names(tmp_path: Path) -> None:
    assert not load_study(_write(tmp_path, report="transfer = false")).tunes_twin
    text = _write(tmp_path).read_text().replace('name = "tfx"', f'name = "{"n" * 60}"')
    p = tmp_path / "long.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match="at most 58 characters"):
        load_study(p)
    p.write_text(text.replace("[report]", "[report]\ntransfer = false"))
    assert not load_study(p).tunes_twin


def test_diverged_ceilings_cover_every_metric_and_bound_hf_power() -> None:
    st = load_study(STUDIES / "hardware.toml")
    ceil = metric_ceilings(st)
    assert set(ceil) == set(METRIC_NAMES)
    # hf_power ≤ (2·u_max)²: the SPEC §11 high-pass of any command in ±u_max stays in ±2·u_max
    u_max, ts = st.plant.u_max, st.simulation.sample_time
    a = 1.0 / (1.0 + 2.0 * math.pi * st.objectives.hf_cutoff_hz * ts)
    rng = np.random.default_rng(0)
    for u in (u_max * np.sign(rng.standard_normal(20000)), rng.uniform(-u_max, u_max, 20000)):
        u[::2] = u_max  # rail-to-rail every sample in places
        y, peak = 0.0, 0.0
        for k in range(1, u.size):
            y = a * (y + u[k] - u[k - 1])
            peak = max(peak, abs(y))
        assert peak <= 2.0 * u_max and peak**2 <= ceil["hf_power"]


def _front(
    trials: list[int], hw: list[tuple[float, float]], ideal: list[tuple[float, float]]
) -> FrontOnLoops:
    """A made-up front: per point (rms, hf_power) on the hardware model and the ideal loop."""

    def m(pts: list[tuple[float, float]]) -> np.ndarray:
        out = np.zeros((len(pts), len(METRIC_NAMES)))
        out[:, METRIC_NAMES.index("rms_error_deg")] = [p[0] for p in pts]
        out[:, METRIC_NAMES.index("hf_power")] = [p[1] for p in pts]
        out[:, METRIC_NAMES.index("saturation")] = 0.1
        return out

    n = np.zeros(len(trials), dtype=int)
    return FrontOnLoops(
        tuple(trials), {"hardware": m(hw), "ideal": m(ideal)}, {"hardware": n, "ideal": n}
    )


def test_fronts_are_compared_at_a_common_hf_power_budget() -> None:
    # hardware-tuned: low RMS only at high hf_power; ideal-tuned: low hf_power, poor RMS on hw
    hw = _front(
        [1, 2, 3], [(0.1, 4.0), (0.3, 1.0), (0.9, 0.25)], [(0.05, 4.0), (0.2, 1.0), (0.6, 0.2)]
    )
    ideal = _front([7, 8], [(0.5, 2.0), (math.inf, math.inf)], [(0.02, 0.5), (0.01, 8.0)])
    # top = min(4, 2) = 2 = the tightest: no middle budget on the hardware model
    assert budgets(hw, ideal, "hardware") == [("tightest common", 2.0), ("no budget", math.inf)]
    got = {(m.loop, m.kind): m for m in match(hw, ideal)}
    tight = got[("hardware", "tightest common")]
    assert tight.budget == 2.0  # the ideal front's only finite point on the hardware model
    assert (tight.hardware_tuned.trial, tight.ideal_tuned.trial) == (2, 7)  # type: ignore[union-attr]
    assert tight.ratio == pytest.approx(0.5 / 0.3)
    free = got[("hardware", "no budget")]
    assert (free.hardware_tuned.trial, free.ideal_tuned.trial) == (1, 7)  # type: ignore[union-attr]
    # ideal loop: ranges [0.2, 4] and [0.5, 8]: tightest 0.5, middle sqrt(0.5 * 4)
    mid = got[("ideal", "middle")]
    assert mid.budget == pytest.approx(math.sqrt(2.0))
    assert (mid.hardware_tuned.trial, mid.ideal_tuned.trial) == (2, 7)  # type: ignore[union-attr]
    assert mid.ratio == pytest.approx(0.02 / 0.2)
    assert got[("ideal", "tightest common")].hardware_tuned.trial == 3  # type: ignore[union-attr]
    assert got[("ideal", "no budget")].ideal_tuned.trial == 8  # type: ignore[union-attr]
    rows = {
        "stabc": TransferRow("stabc", hw, ideal, match(hw, ideal)),
        "bsmc": TransferRow("bsmc", hw, None, (), "no ideal twin"),
    }
    gap = TransferGap("cvar:0.9", 16, rows, Path("x"), ())
    assert gap.statement("stabc") == (
        "STABC at hf_power ≤ 2 V² (tightest common budget) on the hardware model: the "
        "hardware-tuned front tracks 1.7× better (0.3° against the ideal twin's 0.5° RMS, "
        "cvar:0.9); on the ideal loop at hf_power ≤ 0.5 V²: 0.6° against 0.02°."
    )
    assert "no ideal-tuned front to compare (no ideal twin)" in gap.statement("bsmc")
    assert "0.1° RMS at best on the hardware model and 0.05° on the ideal loop" in gap.statement(
        "bsmc"
    )


def test_no_budget_when_a_front_has_no_finite_point() -> None:
    hw = _front([1], [(0.1, 1.0)], [(0.1, 1.0)])
    dead = _front([2], [(math.inf, math.inf)], [(0.2, 3.0)])
    assert budgets(hw, dead, "hardware") == []
    assert [m.loop for m in match(hw, dead)] == ["ideal", "ideal"]  # tightest 3 = top: no middle


# ---- end to end: tune with the twin, resume, report ----------------------------------------


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The tiny effects study tuned with its twin: the twin first interrupted at 5 trials (a
    run of the twin alone in the same storage), then the study run to 8, then resumed to 11."""
    tmp = tmp_path_factory.mktemp("transfer")
    path = _write(tmp, report="transfer = true")
    study = load_study(path)
    url = f"sqlite:///{tmp}/shared.db"
    part = tune(study.without_effects(), TuneOptions(trials=5, storage=url,
                results_root=str(tmp / "scratch")), quiet=True)  # fmt: skip
    assert part.counts == {"stabc": (5, part.counts["stabc"][1])}
    root = tmp / "results"
    s1 = tune(study, TuneOptions(storage=url, results_root=str(root)), quiet=True)
    assert s1.twin is not None and s1.counts["stabc"][0] == s1.twin.counts["stabc"][0] == 8
    assert _complete(url, "tfx/stabc") == _complete(url, "tfx-ideal/stabc") == 8
    s2 = tune(study, TuneOptions(trials=11, storage=url, results_root=str(root)), quiet=True)
    assert s2.twin is not None and s2.counts["stabc"][0] == s2.twin.counts["stabc"][0] == 11
    assert _complete(url, "tfx/stabc") == _complete(url, "tfx-ideal/stabc") == 11
    assert "ideal twin" in s2.to_text() and "ideal/trials.parquet" in s2.to_text()
    return root / "tfx", url


@pytest.mark.slow
def test_twin_results_are_the_ideal_loop_of_the_same_scenarios(tuned: tuple[Path, str]) -> None:
    out, _ = tuned
    main, twin = load_results(out), load_results(out / IDEAL_DIR)
    assert twin.study.name == "tfx-ideal" and not twin.study.simulation.effects
    assert twin.scenarios.digest() == main.scenarios.without_effects().digest()
    np.testing.assert_array_equal(twin.scenarios.friction, main.scenarios.friction)
    for res in (main, twin):
        done = res.trials[res.trials["state"].isin(["COMPLETE", "PRUNED"])]
        assert len(done) == 11 and sorted(done["trial"]) == list(range(11))


@pytest.mark.slow
def test_report_transfer_table_matches_direct_simulations(tuned: tuple[Path, str]) -> None:
    out, _ = tuned
    d = load_report_data(out)
    gap = d.transfer
    assert gap is not None and gap.twin == out / IDEAL_DIR and gap.notes == ()
    main, twin = load_results(out), load_results(out / IDEAL_DIR)
    st = main.study
    ideal_plant = st.plant.model_copy(update={"valve_order": 0})
    scen_hw, scen_id = main.scenarios, main.scenarios.without_effects()

    def direct(g: object, ideal: bool) -> dict[str, float]:
        b = run_batch(
            ideal_plant if ideal else st.plant, [g], scen_id if ideal else scen_hw,  # type: ignore[list-item]
            st.simulation, st.reference, sensors=None if ideal else st.sensors,
            hf_cutoff_hz=st.objectives.hf_cutoff_hz,
        )  # fmt: skip
        agg = aggregate(b.metrics[0].T, st.objectives.aggregate)
        return {m: float(agg[k]) for k, m in enumerate(METRIC_NAMES)}

    row = gap.rows["stabc"]
    assert row.hardware_front is not None and row.ideal_front is not None
    for res, front in ((main, row.hardware_front), (twin, row.ideal_front)):
        k = len(front.trials) // 2  # a point of the front, checked against its own simulation
        n = front.trials[k]
        _, g = trial_gains(res, "stabc", n)
        for loop, ideal in (("ideal", True), ("hardware", False)):
            want = direct(g, ideal)
            for j, m in enumerate(METRIC_NAMES):
                assert front.metrics[loop][k, j] == pytest.approx(want[m], rel=1e-12), (n, loop, m)
        # the stored aggregates of each study are those of its own loop
        own = "hardware" if res is main else "ideal"
        stored = res.trials[(res.trials["trial"] == n) & (res.trials["state"] == "COMPLETE")]
        j = METRIC_NAMES.index("rms_error_deg")
        assert float(stored["rms_error_deg"].iloc[0]) == pytest.approx(
            front.metrics[own][k, j], rel=1e-9
        )
    # the batch of a front is the same as one simulation per point
    m_all, _ = simulate_front(main, "stabc", list(row.hardware_front.trials), st, scen_hw)
    np.testing.assert_allclose(m_all, row.hardware_front.metrics["hardware"], rtol=1e-12)
    assert {m.loop for m in row.matched} == set(LOOPS)
    for m in row.matched:  # every selected point is within its budget and the best there
        for front, p in ((row.hardware_front, m.hardware_tuned), (row.ideal_front, m.ideal_tuned)):
            hf = front.metrics[m.loop][:, METRIC_NAMES.index("hf_power")]
            rms = front.metrics[m.loop][:, METRIC_NAMES.index("rms_error_deg")]
            within = rms[np.isfinite(rms) & (hf <= m.budget)]
            if p is None:
                assert within.size == 0
            else:
                assert p.hf_power <= m.budget and p.rms_error_deg == within.min()
    text = " ".join(b.text + " ".join(b.items) for b in transfer_blocks(d))
    assert "Transfer gap" in text and gap.statement("stabc").split(" (")[0] in text


@pytest.mark.slow
def test_written_report_has_the_section_and_the_twin_has_none(tuned: tuple[Path, str]) -> None:
    from ehstune.report.render import write_report

    out, _ = tuned
    write_report(out, formats=("md",))
    md = (out / "report.md").read_text(encoding="utf-8")
    assert "## Transfer gap" in md and "hf_power budget" in md and "ideal twin's front" in md
    from ehstune.decide.decisionfile import read_decision

    dec = read_decision(out)  # the report computed and wrote the validated decision
    assert dec is not None
    # the decision section's line, when the decision deploys STABC
    assert md.count("Transfer gap (section below): STABC") == (dec.controller == "stabc")
    twin = load_report_data(out / IDEAL_DIR)
    assert twin.transfer is None
    blocks = transfer_blocks(twin)
    assert [b.kind for b in blocks] == ["p"] and "no deployment effects" in blocks[0].text


@pytest.mark.slow
def test_no_twin_when_transfer_is_off(tmp_path: Path) -> None:
    st = load_study(_write(tmp_path, trials=4, report="transfer = false"))
    s = tune(st, TuneOptions(results_root=str(tmp_path / "r")), quiet=True)
    assert s.twin is None and not (tmp_path / "r" / "tfx" / IDEAL_DIR).exists()
    gap = load_report_data(tmp_path / "r" / "tfx").transfer
    assert gap is not None and gap.twin is None and "transfer = true" in gap.notes[0]
    row = gap.rows["stabc"]
    assert row.ideal_front is None and row.hardware_front is not None and row.matched == ()
    assert "no ideal-tuned front to compare" in gap.statement("stabc")
