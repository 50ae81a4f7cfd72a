"""C99 code of an exported controller: the SPEC §3 law in CasADi, generated to C, plus a wrapper.

The law (surfaces, f̂, ĝ with its branch and floor, u_cmd, clipping to u_max and the STABC
integrator update) is written once, symbolically, in :func:`law_function` and turned into C
by CasADi's ``CodeGenerator`` (``ehs_law.c``/``.h``). It mirrors
:func:`ehstune.controllers.control_law` operation by operation, in the same order, so that
IEEE double arithmetic gives the same bits:
the terms that the simulator's uniform gain row zeroes out (for example ``k2·s2`` of the STABC)
are left out here, which is exact (x − 0·y = x for finite y).

What CasADi cannot express is a hand-written template (``templates/ehs_controller.*.in``): C
types (the gains struct and the controller struct that owns the integrator state ``v``), the
init/reset/step API with scalar arguments, argument validation in ``init`` and the pointer
marshalling into the generated function, and one fault policy (a non-finite u_cmd gives
0 V, rather than the full-scale command fmin/fmax would make of it, and the integrator is
not advanced). No law arithmetic lives in
the template.

CasADi's ``sign`` returns ±0 for ±0 where the simulator's ``sgn`` returns +0; a gain times
either is a zero, which changes no sum that is not itself zero.
"""

from __future__ import annotations

import math
import re
import tempfile
from importlib import resources
from pathlib import Path
from string import Template
from typing import TYPE_CHECKING

import casadi as ca

from ..controllers import GAIN_NAMES, Controller
from ..fileio import atomic_write_text

if TYPE_CHECKING:
    from .gainsfile import GainsFile

#: Measurement and reference arguments of the step function, in order (SI units).
MEASUREMENTS: tuple[str, ...] = ("theta", "omega", "p1", "p2")
REFERENCE: tuple[str, ...] = ("theta_d", "theta_d1", "theta_d2", "theta_d3")
#: Nominal plant parameters the law uses (SPEC §1 names).
LAW_PLANT: tuple[str, ...] = ("A", "I", "B", "V01", "V02", "Ps", "Pr", "kt", "beta")

#: Generated (CasADi) and hand-written (template) files of an export directory.
LAW_FILES: tuple[str, ...] = ("ehs_law.c", "ehs_law.h")
WRAPPER_FILES: tuple[str, ...] = ("ehs_controller.c", "ehs_controller.h")
C_FILES: tuple[str, ...] = (*LAW_FILES, *WRAPPER_FILES)

#: gcc flags every file must compile cleanly with; CasADi's generated functions keep unused
#: parameters (iw, w, mem) in their signature, so ehs_law.c alone adds GENERATED_EXTRA_FLAGS.
STRICT_FLAGS: tuple[str, ...] = ("-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-O2")
GENERATED_EXTRA_FLAGS: tuple[str, ...] = ("-Wno-unused-parameter",)

_UNITS = {
    "c": "1/s",
    "k1": "1/s",
    "eta1": "rad/s^2",
    "eta2": "STABC: rad^0.5/s^2, BSMC: rad/s^3",
    "eta3": "rad/s^4",
    "lambda": "1",
    "k2": "1/s",
    "eps": "1 (derived: eta3/(2*eta2))",
    "sample_time": "s",
    "u_max": "V",
    "A": "m^3/rad",
    "I": "kg*m^2",
    "B": "N*m*s/rad",
    "V01": "m^3",
    "V02": "m^3",
    "Ps": "Pa",
    "Pr": "Pa",
    "kt": "m^3/s/V/sqrt(Pa)",
    "beta": "Pa",
}


def gains_fields(controller: Controller) -> tuple[str, ...]:
    """Fields of the C ``ehs_gains`` struct, in order (all ``double``)."""
    return (*GAIN_NAMES[controller], "sample_time", "u_max", *LAW_PLANT)


def has_integrator(controller: Controller) -> bool:
    """Whether the law carries the super-twisting integrator state ``v``."""
    return controller == "stabc"


def law_inputs(controller: Controller) -> tuple[str, ...]:
    """Scalar inputs of the generated function: measurements, reference, [v], gains struct."""
    state = ("v",) if has_integrator(controller) else ()
    return (*MEASUREMENTS, *REFERENCE, *state, *gains_fields(controller))


def law_outputs(controller: Controller) -> tuple[str, ...]:
    """Scalar outputs: applied command u [V], u_cmd [V], s1, s2 and, for STABC, v after the step."""
    return ("u", "u_cmd", "s1", "s2", *(("v_next",) if has_integrator(controller) else ()))


def law_function(controller: Controller, cross_term: str = "paper") -> ca.Function:
    """The SPEC §3 law of ``controller`` as a CasADi SX function named ``ehs_law``.

    Inputs and outputs are scalars named by :func:`law_inputs` and :func:`law_outputs`. The
    expression order is that of :func:`ehstune.controllers.control_law` (see module docstring).
    """
    if controller not in GAIN_NAMES:
        raise ValueError(f"unknown controller {controller!r}")
    if controller == "stabc" and cross_term not in ("paper", "none"):
        raise ValueError(f"cross_term must be 'paper' or 'none', got {cross_term!r}")
    x = {n: ca.SX.sym(n) for n in law_inputs(controller)}
    th, om, p1, p2 = (x[n] for n in MEASUREMENTS)
    thd, thd1, thd2, thd3 = (x[n] for n in REFERENCE)
    c, k1, eta1, eta2 = x["c"], x["k1"], x["eta1"], x["eta2"]
    A, I, B, V01, V02 = x["A"], x["I"], x["B"], x["V01"], x["V02"]
    Ps, Pr, kt, beta = x["Ps"], x["Pr"], x["kt"], x["beta"]
    # SPEC §3.1, shared outer loop
    b_i = B / I
    e = th - thd
    de = om - thd1
    s1 = de + c * e
    x3 = A * (p1 - p2) / I
    x3d = b_i * om + thd2 - c * de - k1 * s1 - eta1 * ca.sign(s1)
    s2 = x3 - x3d
    acc = x3 - b_i * om
    dx3d = b_i * acc + thd3 - c * (acc - thd2) - k1 * (acc - thd2 + c * de)
    v1 = V01 + A * th
    v2 = V02 - A * th
    f_hat = -om * beta * A * A / I * (1.0 / v1 + 1.0 / v2)
    abs_s2 = ca.fabs(s2)
    sg2 = ca.sign(s2)
    if controller == "stabc":  # SPEC §3.2; the uniform row has a0 = 0, st = 1, k2 = 0
        eps = x["eta3"] / (2.0 * eta2)
        if cross_term == "paper":
            a1 = 1.0 / (x["lambda"] + 4.0 * eps * eps - 2.0 * eps)
            # CasADi simplifies (1/d)·|s2| to |s2|/d: at most one rounding apart from the
            # simulator's precomputed reciprocal, in a term that does not feed s2 or v.
            n = -s1 * (a1 * abs_s2) - f_hat
        else:
            n = -f_hat
        n = n + dx3d - eta2 * sg2 * ca.sqrt(abs_s2) + x["v"]
    else:  # SPEC §3.3; the uniform row has a0 = 1, a1 = 0, st = 0, v = 0
        n = -s1 - f_hat + dx3d - eta2 * sg2 - x["k2"] * s2
    # ĝ evaluated on the branch of sgn N (SPEC §3.1), floored at 1 % of its mid-stroke value
    pos = n >= 0.0
    dp1 = ca.if_else(pos, Ps - p1, p1 - Pr)
    dp2 = ca.if_else(pos, p2 - Pr, Ps - p2)
    g = beta * A / I * kt * (ca.sqrt(ca.fmax(dp1, 0.0)) / v1 + ca.sqrt(ca.fmax(dp2, 0.0)) / v2)
    half = ca.sqrt(0.5 * (Ps - Pr))
    g_min = 0.01 * beta * A / I * kt * (half / V01 + half / V02)  # = controllers.g_floor
    u_cmd = n / ca.fmax(g, g_min)
    u = ca.fmin(ca.fmax(u_cmd, -x["u_max"]), x["u_max"])  # SPEC §3.5
    outs = [u, u_cmd, s1, s2]
    if has_integrator(controller):  # v ← v − η3·sgn(s2)·Ts, after u (SPEC §3.2)
        outs.append(x["v"] - x["eta3"] * sg2 * x["sample_time"])
    names_in = list(law_inputs(controller))
    return ca.Function(
        "ehs_law", [x[n] for n in names_in], outs, names_in, list(law_outputs(controller))
    )


def c_literal(x: float) -> str:
    """A C double literal that parses back to exactly ``x`` (shortest round-trip repr)."""
    if not math.isfinite(x):
        raise ValueError(f"cannot write a non-finite C literal ({x!r})")
    r = repr(float(x))
    return r if any(ch in r for ch in ".en") else r + ".0"


def comment_block(gf: GainsFile) -> list[str]:
    """Gains, law constants, objectives, margins and provenance as C comment lines."""
    pv = gf.provenance
    lines = [
        f"Exported {gf.controller} controller, cross term: {gf.cross_term}.",
        f"Generated by ehstune {pv.ehstune_version} from gains.json, sha256 {gf.sha256}.",
        "Do not edit: re-export instead (`ehstune export`), then `ehstune verify`.",
        "",
        "Provenance:",
        f"  study            {pv.study or 'none'}",
        f"  controller study {pv.controller_study or 'none'}",
        f"  trial            {'none' if pv.trial is None else pv.trial}",
        f"  seed             {pv.seed}",
        f"  scenario set     sha256 {pv.scenario_digest}",
        f"  git commit       {pv.git_commit or 'unknown'}",
        f"  exported         {pv.created_utc}",
        "",
        "Gains and law constants (SI):",
    ]
    values = {**gf.gains, "sample_time": gf.sample_time, "u_max": gf.plant.u_max}
    values.update({k: getattr(gf.plant, k) for k in LAW_PLANT})
    for k, v in values.items():
        lines.append(f"  {k:<12} = {c_literal(v):<24} {_UNITS.get(k, '')}")
    agg = gf.evaluation.aggregate
    lines += ["", f"Objectives at export ({agg} over {gf.evaluation.n_scenarios} scenarios):"]
    for k, val in gf.objectives.values.items():
        lines.append(f"  {k:<15} = {'diverged' if val is None else f'{val:.6g}'}")
    lines += ["", "Stability margins at export (positive = condition holds):"]
    if gf.stability.margins is None:
        lines.append(f"  not computed: {gf.stability.note}")
    else:
        for k, m in gf.stability.margins.items():
            shown = "n/a" if m.margin is None else f"{m.margin:.6g}"
            lines.append(f"  {k:<15} = {shown} ({'ok' if m.ok else 'NOT satisfied'})")
    return lines


#: C99 keywords: never usable as a struct field or macro value identifier.
C_KEYWORDS: frozenset[str] = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if "
    "inline int long register restrict return short signed sizeof static struct switch typedef "
    "union unsigned void volatile while _Bool _Complex _Imaginary".split()
)
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,62}")


def c_identifier(name: str) -> str:
    """``name`` if it is a plain C identifier (ASCII, not a keyword, ≤ 63 chars), else ValueError.

    Every name the generated code uses as a token (struct fields, the controller kind) passes
    through here: no other user string reaches the C code outside an escaped comment.
    """
    if not isinstance(name, str) or not _IDENT.fullmatch(name) or name in C_KEYWORDS:
        raise ValueError(f"{name!r} is not a valid C identifier")
    return name


def c_comment_text(text: str) -> str:
    """``text`` as printable ASCII that cannot end, nest or splice a C comment.

    Every character outside printable ASCII (0x20-0x7e: control characters, DEL, newlines,
    non-ASCII) and every backslash becomes ``<U+XXXX>``; a ``?`` after a ``?`` (the start of
    a trigraph such as ``??/``, a backslash in C99) becomes ``<U+003F>``; the ``/`` of ``*/``
    and the ``*`` of ``/*`` become ``<U+002F>`` and ``<U+002A>``. The result holds no ``*/``,
    ``/*``, ``??``, backslash or line break, so nothing in it can leave the comment.
    """
    out: list[str] = []
    prev = ""
    for ch in text:
        code = ord(ch)
        bad = (
            not 0x20 <= code <= 0x7E
            or ch == "\\"
            or (ch == "?" and prev == "?")
            or (ch == "/" and prev == "*")
            or (ch == "*" and prev == "/")
        )
        piece = f"<U+{code:04X}>" if bad else ch
        out.append(piece)
        prev = piece[-1]
    return "".join(out)


def _c_comment(lines: list[str]) -> str:
    """A C block comment of ``lines``, each escaped by :func:`c_comment_text`."""
    body = "\n".join((" * " + c_comment_text(ln)).rstrip() for ln in lines)
    return "/*\n" + body + "\n */\n"


def _hex64(digest: str) -> str:
    if not re.fullmatch(r"[0-9a-f]{64}", digest):
        raise ValueError(f"not a SHA-256 hex digest: {digest!r}")
    return digest


def _template(name: str) -> Template:
    return Template(
        resources.files("ehstune.deploy").joinpath("templates", name).read_text("utf-8")
    )


def _wrapper_sources(gf: GainsFile, law: ca.Function) -> dict[str, str]:
    ctl: Controller = gf.controller
    fields = tuple(c_identifier(f) for f in gains_fields(ctl))
    values = {**gf.gains, "sample_time": gf.sample_time, "u_max": gf.plant.u_max}
    values.update({k: getattr(gf.plant, k) for k in LAW_PLANT})
    struct = "\n".join(
        f"    double {f + ';':<12} /* {c_comment_text(_UNITS.get(f, ''))} */" for f in fields
    )
    init = ", \\\n".join(f"    .{f} = {c_literal(values[f])}" for f in fields)
    ge0 = {"k2", "B", "Pr"}  # may be zero
    checks = [
        f"    if (!(isfinite(g->{f}) && g->{f} {'>=' if f in ge0 else '>'} 0.0)) return -{i + 1};"
        for i, f in enumerate(fields)
    ]
    checks.append(f"    if (!(g->Pr < g->Ps)) return -{len(fields) + 1};")
    if ctl == "stabc" and gf.cross_term == "paper":
        checks.append(
            "    if (!(g->lambda + 4.0 * (g->eta3 / (2.0 * g->eta2)) * (g->eta3 / (2.0 * g->eta2))"
            f" - 2.0 * (g->eta3 / (2.0 * g->eta2)) > 0.0)) return -{len(fields) + 2};"
        )
    state = "\n    double v;           /* super-twisting integrator state [rad/s^3] */"
    args = [f"    arg[{i}] = &{n};" for i, n in enumerate(MEASUREMENTS + REFERENCE)]
    j = len(args)
    if has_integrator(ctl):
        args.append(f"    arg[{j}] = &ctl->v;")
        j += 1
    args += [f"    arg[{j + i}] = &g->{f};" for i, f in enumerate(fields)]
    outs = {"u": "&u", "u_cmd": "&ctl->u_cmd", "s1": "&ctl->s1", "s2": "&ctl->s2"}
    outs["v_next"] = "&v_next"
    res = [f"    res[{i}] = {outs[n]};" for i, n in enumerate(law_outputs(ctl))]
    subs = {
        "comment": _c_comment(comment_block(gf)),
        "controller": c_identifier(ctl),
        "cross_term": c_identifier(gf.cross_term),
        "sha256": _hex64(gf.sha256),
        "has_integrator": "1" if has_integrator(ctl) else "0",
        "gains_struct": struct,
        "gains_init": init,
        "state_fields": state if has_integrator(ctl) else "",
        "checks": "\n".join(checks),
        "reset_state": "    ctl->v = 0.0;\n" if has_integrator(ctl) else "",
        "n_arg": str(law.sz_arg()),
        "n_res": str(law.sz_res()),
        "n_iw": str(max(1, law.sz_iw())),
        "n_w": str(max(1, law.sz_w())),
        "args": "\n".join(args),
        "res": "\n".join(res),
        "v_next_decl": "    double v_next = 0.0;\n" if has_integrator(ctl) else "",
        "v_store": "    ctl->v = v_next;\n" if has_integrator(ctl) else "",
    }
    return {
        "ehs_controller.h": _template("ehs_controller.h.in").substitute(subs),
        "ehs_controller.c": _template("ehs_controller.c.in").substitute(subs),
    }


def generate_sources(gf: GainsFile) -> dict[str, str]:
    """The four C files of an export (name → text) for the gains file ``gf``; deterministic."""
    law = law_function(gf.controller, gf.cross_term)
    head = _c_comment(comment_block(gf))
    with tempfile.TemporaryDirectory(prefix="ehstune-cg-") as tmp:
        cg = ca.CodeGenerator("ehs_law.c", {"with_header": True})
        cg.add(law)
        cg.generate(str(Path(tmp)) + "/")
        out = {n: head + (Path(tmp) / n).read_text("utf-8") for n in LAW_FILES}
    out.update(_wrapper_sources(gf, law))
    return out


def write_sources(gf: GainsFile, out_dir: str | Path) -> list[Path]:
    """Write :func:`generate_sources` into ``out_dir`` (atomically); returns the paths."""
    return [atomic_write_text(Path(out_dir) / n, t) for n, t in generate_sources(gf).items()]
