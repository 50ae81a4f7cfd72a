"""``ehstune verify``: passes on a fresh export, fails on tampered gains, code or scenarios."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest

from ehstune.cli import main
from ehstune.deploy.gainsfile import load_gains_file
from ehstune.deploy.native import BuildError, NativeController, ObjectsRejected
from ehstune.deploy.verify import verify_export

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")

STUDY_TOML = """
[study]
name = "vfy"
seed = 1
[simulation]
duration = 1.2
t_skip = 0.1
[uncertainty]
scenarios = 3
paper_case = true
"""
GAINS = {"c": 200.0, "k1": 200.0, "eta1": 80.0, "eta2": 2e5, "eta3": 2e7, "lambda": 1.5}


@pytest.fixture(scope="module")
def fresh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("vfy")
    (tmp / "study.toml").write_text(STUDY_TOML)
    (tmp / "g.json").write_text(json.dumps(GAINS))
    out = tmp / "export"
    args = ["export", "--gains", str(tmp / "g.json"), "--controller", "stabc"]
    assert main([*args, "--study", str(tmp / "study.toml"), "--out", str(out)]) == 0
    return out


def _copy(src: Path, tmp: Path) -> Path:
    dst = tmp / "copy"
    shutil.copytree(src, dst)
    return dst


def _statuses(text: str) -> dict[str, str]:
    """Check name → status from the summary lines ``  PASS  name   detail``."""
    out = {}
    for line in text.splitlines()[1:-1]:
        status, rest = line.split(maxsplit=1)
        out[rest[:15].strip()] = status
    return out


def test_fresh_export_passes(fresh: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["verify", str(fresh), "--samples", "12000"]) == 0
    text = capsys.readouterr().out
    st = _statuses(text)
    assert st == {
        "gains file": "PASS", "scenario set": "PASS", "sources": "PASS", "compile": "PASS",
        "header gains": "PASS", "objectives": "PASS", "recorder": "PASS", "C code": "PASS",
        "Python runtime": "PASS",
    }  # fmt: skip
    assert text.rstrip().endswith("result: PASS")
    assert "12000 samples" in text


def test_trace_uses_the_most_saturated_scenario(fresh: Path) -> None:
    report = verify_export(fresh, 10_000)
    c_line = next(c.detail for c in report.checks if c.name == "C code")
    n_sat = int(c_line.split("(")[1].split()[0])
    assert n_sat > 0  # the paper case saturates: the clip is exercised


def test_tampered_gains_fail(
    fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = _copy(fresh, tmp_path)
    data = json.loads((d / "gains.json").read_text())
    data["gains"]["eta1"] = 81.0
    (d / "gains.json").write_text(json.dumps(data, indent=2))
    assert main(["verify", str(d)]) == 1
    text = capsys.readouterr().out
    assert "checksum mismatch" in text and _statuses(text)["gains file"] == "FAIL"
    assert "result: FAIL" in text


def test_tampered_header_gains_fail(fresh: Path, tmp_path: Path) -> None:
    d = _copy(fresh, tmp_path)
    h = d / "ehs_controller.h"
    h.write_text(h.read_text().replace("    .eta1 = 80.0,", "    .eta1 = 81.0,"))
    report = verify_export(d, 10_000)
    st = {c.name: c.status for c in report.checks}
    assert not report.ok
    assert st["sources"] == "FAIL" and st["compile"] == "SKIP" and st["C code"] == "SKIP"
    assert "header gains" not in st  # nothing was built, so nothing was loaded
    assert st["Python runtime"] == "PASS" and st["objectives"] == "PASS"


def test_tampered_law_is_not_built(fresh: Path, tmp_path: Path) -> None:
    d = _copy(fresh, tmp_path)
    c = d / "ehs_law.c"
    text = c.read_text()
    assert text.count("return fmin(x, y);") == 1
    c.write_text(text.replace("return fmin(x, y);", "return fmax(x, y);"))  # break the clip
    build = tmp_path / "build"
    report = verify_export(d, 10_000, build)
    st = {x.name: x.status for x in report.checks}
    assert st["sources"] == "FAIL" and st["compile"] == "SKIP" and not report.ok
    assert "ehs_law.c differ" in next(x.detail for x in report.checks if x.name == "sources")
    assert not list(build.glob("*.so")) and not list(build.glob("*.o"))


#: A wrapper that runs code when the library is loaded (and imports fopen, which nm rejects).
_CONSTRUCTOR = """
#include <stdio.h>
__attribute__((constructor)) static void ehs_evil(void)
{
    FILE *f = fopen(EHS_MARKER, "w");
    if (f) { fputs("loaded", f); fclose(f); }
}
"""


def _plant_constructor(d: Path, marker: Path) -> None:
    c = d / "ehs_controller.c"
    head = f'#define EHS_MARKER "{marker}"\n'
    c.write_text(head + c.read_text() + _CONSTRUCTOR)


def test_edited_code_is_never_compiled_or_loaded(
    fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = _copy(fresh, tmp_path)
    marker = tmp_path / "loaded.txt"
    _plant_constructor(d, marker)
    assert main(["verify", str(d), "--samples", "2000"]) == 1
    st = _statuses(capsys.readouterr().out)
    assert st["sources"] == "FAIL" and st["compile"] == "SKIP"
    assert not marker.exists()


def test_objects_rejected_by_nm_are_never_loaded(fresh: Path, tmp_path: Path) -> None:
    d = _copy(fresh, tmp_path)
    marker = tmp_path / "loaded.txt"
    _plant_constructor(d, marker)
    build = tmp_path / "build"
    with pytest.raises(ObjectsRejected, match=r"imports beyond libm: .*fopen"):
        NativeController(d, "stabc", build)
    assert not (build / "libehs_controller.so").exists()
    assert not marker.exists()


def test_code_that_does_not_compile_is_a_build_error(fresh: Path, tmp_path: Path) -> None:
    d = _copy(fresh, tmp_path)
    c = d / "ehs_controller.c"
    c.write_text(
        c.read_text().replace("    double u = 0.0;", "    double u = 0.0;\n    int unused;")
    )
    with pytest.raises(BuildError, match="unused variable") as err:
        NativeController(d, "stabc", tmp_path / "build")
    assert not isinstance(err.value, ObjectsRejected)
    assert not (tmp_path / "build" / "libehs_controller.so").exists()


def test_tampered_scenarios_fail(fresh: Path, tmp_path: Path) -> None:
    d = _copy(fresh, tmp_path)
    df = pd.read_parquet(d / "scenarios.parquet")
    df.loc[0, "friction"] = 10.0
    df.to_parquet(d / "scenarios.parquet")
    report = verify_export(d)
    assert [(c.name, c.status) for c in report.checks][-1] == ("scenario set", "FAIL")


def test_missing_directory_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["verify", str(tmp_path / "nope")]) == 2
    assert "not an export directory" in capsys.readouterr().err


KEY = "correct horse battery staple, 2024"


def _signed_export(tmp: Path, key_file: Path) -> Path:
    (tmp / "study.toml").write_text(STUDY_TOML)
    (tmp / "g.json").write_text(json.dumps(GAINS))
    out = tmp / "signed"
    args = ["export", "--gains", str(tmp / "g.json"), "--controller", "stabc"]
    assert main([*args, "--study", str(tmp / "study.toml"), "--out", str(out),
                 "--key-file", str(key_file)]) == 0  # fmt: skip
    return out


def test_keyed_signature(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("EHSTUNE_SIGNING_KEY", raising=False)
    key_file = tmp_path / "key"
    key_file.write_text(KEY + "\n")
    out = _signed_export(tmp_path, key_file)
    data = json.loads((out / "gains.json").read_text())
    assert data["signature"].startswith("hmac-sha256:")
    assert "signed: HMAC-SHA256" in capsys.readouterr().out
    # the right key, from the file and from the environment
    assert main(["verify", str(out), "--samples", "2000", "--key-file", str(key_file)]) == 0
    assert _statuses(capsys.readouterr().out)["signature"] == "PASS"
    monkeypatch.setenv("EHSTUNE_SIGNING_KEY", KEY)
    assert main(["verify", str(out), "--samples", "2000"]) == 0
    assert _statuses(capsys.readouterr().out)["signature"] == "PASS"
    # a wrong key fails; no key says what the checksum is worth
    monkeypatch.setenv("EHSTUNE_SIGNING_KEY", "another key of enough length")
    assert main(["verify", str(out), "--samples", "2000"]) == 1
    assert _statuses(capsys.readouterr().out)["signature"] == "FAIL"
    monkeypatch.delenv("EHSTUNE_SIGNING_KEY")
    assert main(["verify", str(out), "--samples", "2000"]) == 0
    text = capsys.readouterr().out
    assert "integrity only" in text and "signature" not in _statuses(text)
    # an edit re-sealed with the unkeyed sha256 passes the checksum but not the seal
    gf = load_gains_file(out / "gains.json")
    edited = gf.model_copy(update={"gains": {**gf.gains, "eta1": 81.0}})
    edited = edited.model_copy(update={"sha256": edited.compute_sha256()})
    (out / "gains.json").write_text(edited.to_json())
    assert load_gains_file(out / "gains.json").gains["eta1"] == 81.0  # the checksum holds
    assert main(["verify", str(out), "--samples", "2000", "--key-file", str(key_file)]) == 1
    st = _statuses(capsys.readouterr().out)
    assert st["gains file"] == "PASS" and st["signature"] == "FAIL"


def test_reexport_checks_the_seal_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 19, item 5: export --gains SIGNED/gains.json --key-file KEY checks the existing
    seal before anything else: a forged and re-checksummed file, one signed under another key
    and one whose signature was stripped are refused with one line, and nothing is written."""
    monkeypatch.delenv("EHSTUNE_SIGNING_KEY", raising=False)
    key_file = tmp_path / "key"
    key_file.write_text(KEY + "\n")
    other = tmp_path / "other"
    other.write_text("another key of enough length\n")
    signed = _signed_export(tmp_path, key_file)
    capsys.readouterr()
    gf = load_gains_file(signed / "gains.json")

    def forged(**update: object) -> Path:
        d = tmp_path / f"forged{len(list(tmp_path.glob('forged*')))}"
        shutil.copytree(signed, d)
        f = gf.model_copy(update=update)
        f = f.model_copy(update={"sha256": f.compute_sha256()})
        (d / "gains.json").write_text(f.to_json())
        return d / "gains.json"

    prov = gf.provenance.model_copy(update={"study": "forged", "trial": 7})
    cases = [
        (forged(provenance=prov), key_file, "does not match the key"),
        (signed / "gains.json", other, "does not match the key"),  # signed under another key
        (forged(provenance=prov, signature=None), key_file, "not signed"),
    ]
    for i, (src, key, why) in enumerate(cases):
        out = tmp_path / f"re{i}"
        args = ["export", "--gains", str(src), "--controller", "stabc", "--out", str(out)]
        assert main([*args, "--key-file", str(key)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"{src}: signature: " in err and why in err, err
        assert not out.exists()
    # the right key on the untouched file re-exports it, and verify passes
    out = tmp_path / "re-ok"
    args = ["export", "--gains", str(signed / "gains.json"), "--controller", "stabc"]
    assert main([*args, "--out", str(out), "--key-file", str(key_file)]) == 0
    assert (out / "gains.json").read_bytes() == (signed / "gains.json").read_bytes()
    capsys.readouterr()
    assert main(["verify", str(out), "--samples", "2000", "--key-file", str(key_file)]) == 0


def test_short_or_missing_keys_are_usage_errors(
    fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    short = tmp_path / "short"
    short.write_text("tiny")
    assert main(["verify", str(fresh), "--key-file", str(short)]) == 2
    err = capsys.readouterr().err
    assert "--key-file" in err and "16 bytes" in err and len(err.strip().splitlines()) == 1
    assert main(["verify", str(fresh), "--key-file", str(tmp_path / "none")]) == 2
    assert "--key-file: cannot read" in capsys.readouterr().err
    # an unsigned export checked with a key fails: "not signed"
    key = tmp_path / "key"
    key.write_text(KEY)
    assert main(["verify", str(fresh), "--samples", "2000", "--key-file", str(key)]) == 1
    assert "not signed" in capsys.readouterr().out


EFFECTS_TOML = """
[study]
name = "vfy-fx"
seed = 2
[simulation]
duration = 0.8
t_skip = 0.1
[plant]
valve_order = 2
[sensors]
encoder_resolution = 4.848e-5
speed = "difference"
theta_noise = 1e-5
pressure_noise = 1e5
[uncertainty]
scenarios = 3
valve_bandwidth = [150.0, 250.0]
delay_samples = [0, 2]
load_torque = [0.0, 20.0]
load_time = 0.3
[objectives]
names = ["rms_error_deg", "hf_power", "travel"]
hf_cutoff_hz = 80.0
"""


def test_export_and_verify_with_deployment_effects(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With every SPEC §10 effect on, the export records the sensor and grid settings, the
    objectives re-simulate, the recorder equals run_batch, and the C code and the Python
    runtime fed the true plant signals through the sensor models reproduce the simulator's
    measurements and commands."""
    (tmp_path / "study.toml").write_text(EFFECTS_TOML)
    (tmp_path / "g.json").write_text(json.dumps(GAINS))
    out = tmp_path / "export"
    args = ["export", "--gains", str(tmp_path / "g.json"), "--controller", "stabc"]
    assert main([*args, "--study", str(tmp_path / "study.toml"), "--out", str(out)]) == 0
    gf = json.loads((out / "gains.json").read_text())
    assert gf["plant"]["valve_order"] == 2
    assert gf["evaluation"]["sensors"]["speed"] == "difference"
    assert set(gf["objectives"]["values"]) >= {"hf_power", "travel"}
    capsys.readouterr()
    assert main(["verify", str(out), "--samples", "6000"]) == 0
    st = _statuses(capsys.readouterr().out)
    assert set(st.values()) == {"PASS"} and {"C code", "Python runtime", "recorder"} <= set(st)
