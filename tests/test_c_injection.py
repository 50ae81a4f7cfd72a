"""No string of a gains file reaches the generated C except as a validated identifier or an
escaped comment: splicing, trigraphs, comment terminators and control characters included."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehstune.deploy.codegen import C_FILES, _c_comment, c_comment_text, c_identifier
from ehstune.deploy.exportdir import export_from_gains
from ehstune.deploy.gainsfile import GainsFile, load_gains_file, write_gains_file
from ehstune.study import parse_study

GCC = shutil.which("gcc")
needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc is not installed")

#: Each payload tries to end the comment and declare ``ehs_injected`` as live code.
PAYLOADS: dict[str, str] = {
    "star slash": "x */ int ehs_injected; /* y",
    "backslash-newline splice": "x *\\\n/ int ehs_injected; /* y",
    "trigraph splice": "x *??/\n/ int ehs_injected; /* y",
    "crlf splice": "x *\\\r\n/ int ehs_injected; /* y",
    "newline then directive": "x\n#define ehs_injected 1\nint ehs_injected;",
    "nested opener": "/* */ int ehs_injected; /*",
    "form feed and NUL": "x\f\x00*/ int ehs_injected;",
    "unicode line separator": "x\u2028*/ int ehs_injected; /*",
    "trailing backslash": "int ehs_injected; \\",
    "trailing trigraph": "int ehs_injected; ??/",
}
SMALL = {
    "study": {"name": "inj", "seed": 0, "controllers": ["stabc"]},
    "simulation": {"duration": 0.2, "t_skip": 0.05},
    "uncertainty": {
        "scenarios": 0,
        "fixed": [
            {"leakage_scale": 1.0, "friction": 20.0, "delta_f_before": 0.2, "delta_f_after": 0.2}
        ],
    },
}
GAINS = {"c": 200.0, "k1": 200.0, "eta1": 80.0, "eta2": 2e5, "eta3": 2e7, "lambda": 1.5}


def _clean(s: str) -> None:
    """The invariants of :func:`c_comment_text`'s output."""
    assert all(0x20 <= ord(ch) <= 0x7E for ch in s)
    for bad in ("*/", "/*", "??", "\\"):
        assert bad not in s


def test_escaper_handles_every_control_character_and_non_ascii() -> None:
    for code in [*range(0x20), 0x7F, 0x80, 0xA7, 0x2028, 0xFEFF, 0x1F600]:
        out = c_comment_text(f"a{chr(code)}b")
        _clean(out)
        assert out == f"a<U+{code:04X}>b"


def test_escaper_breaks_terminators_splices_and_trigraphs() -> None:
    for text in ["*/", "/*", "\\", "??/", "??=", "??'", "???/", "*//*", "a\\\nb", "**//"]:
        _clean(c_comment_text(text))
    assert c_comment_text("*/") == "*<U+002F>"
    assert c_comment_text("??/") == "?<U+003F>/"
    assert c_comment_text("a\\") == "a<U+005C>"
    assert c_comment_text("rad/s^2 small/stabc 2024-01-01T00:00:00+00:00") == (
        "rad/s^2 small/stabc 2024-01-01T00:00:00+00:00"
    )  # ordinary text is kept as it is


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.characters(max_codepoint=0x10FFFF), max_size=40))
def test_escaper_output_is_always_inert(text: str) -> None:
    _clean(c_comment_text(text))
    block = _c_comment([text, "*" + text, text + "?", "/" + text])  # as the export writes it
    assert block.startswith("/*\n") and block.endswith("\n */\n")
    assert block.count("*/") == 1 and block.count("/*") == 1
    assert "??" not in block and "\\" not in block


def test_identifiers_are_validated() -> None:
    for ok in ("stabc", "eta2", "lambda", "u_max", "_x"):
        assert c_identifier(ok) == ok
    for bad in ("", "2x", "a b", "a;b", "stabc\n", "double", "ε", "x" * 64, "a-b"):
        with pytest.raises(ValueError):
            c_identifier(bad)


@needs_gcc
def test_escaped_comments_are_comments_to_gcc(tmp_path: Path) -> None:
    """Preprocessed by gcc -std=c99 (trigraphs on), no payload leaves its comment."""
    body = "".join(f"/* {c_comment_text(p)} */\n" for p in PAYLOADS.values())
    src = tmp_path / "c.c"
    src.write_text(body + "int ehs_ok;\n")
    out = subprocess.run(
        [GCC, "-std=c99", "-pedantic", "-Wall", "-Werror", "-E", str(src)],  # type: ignore[list-item]
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "ehs_ok" in out and "ehs_injected" not in out


@pytest.fixture(scope="module")
def base_export(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("inj")
    (tmp / "g.json").write_text(json.dumps(GAINS))
    out = tmp / "base"
    export_from_gains(tmp / "g.json", "stabc", out, study=parse_study(SMALL))
    return out


def _hostile_gains_file(base: Path, payload: str, dest: Path) -> Path:
    """``base``'s gains file with ``payload`` in every free-text field, resealed."""
    gf = load_gains_file(base / "gains.json")
    pv = gf.provenance.model_copy(
        update={"study": payload, "controller_study": payload, "git_commit": payload}
    )
    assert gf.stability.margins is not None
    margins = {f"{k}{payload}": m for k, m in gf.stability.margins.items()}
    stab = gf.stability.model_copy(update={"margins": margins})
    bad = gf.model_copy(update={"provenance": pv, "stability": stab})
    bad = GainsFile.model_validate({**bad.model_dump(mode="json"), "sha256": bad.compute_sha256()})
    dest.mkdir()
    shutil.copy(base / "scenarios.parquet", dest / "scenarios.parquet")
    return write_gains_file(bad, dest / "gains.json")


@needs_gcc
@pytest.mark.parametrize("name", list(PAYLOADS))
def test_hostile_gains_file_puts_no_code_into_the_export(
    base_export: Path, tmp_path: Path, name: str
) -> None:
    src = _hostile_gains_file(base_export, PAYLOADS[name], tmp_path / "src")
    assert load_gains_file(src).provenance.study == PAYLOADS[name]  # accepted, sealed
    out = tmp_path / "out"
    export_from_gains(src, "stabc", out)
    for n in C_FILES:
        text = (out / n).read_text("ascii")  # printable ASCII only
        assert "ehs_injected" in text  # the payload is there, as comment text
    for n in ("ehs_controller.c", "ehs_law.c"):
        pre = subprocess.run(
            [GCC, "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror",  # type: ignore[list-item]
             "-Wno-unused-parameter", f"-I{out}", "-E", str(out / n)],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        assert "ehs_injected" not in pre
