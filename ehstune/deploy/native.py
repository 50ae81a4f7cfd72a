"""Build the exported C code with gcc and drive it from Python through ctypes.

The deployment sources are compiled with :data:`ehstune.deploy.codegen.STRICT_FLAGS` (the
CasADi file adds only ``-Wno-unused-parameter``) and linked, with a test harness
(``templates/ehs_harness.c.in``, never exported), into a shared library in a caller-owned
directory. The harness calls the public API exactly as deployment code would:
``ehs_controller_init`` with ``EHS_GAINS_EXPORTED`` (the values in the header), then
``ehs_controller_step`` once per sample, fed either given measurements (:meth:`run`) or, in
:meth:`NativeController.run_rig`, the sensor models and delay line of SPEC §10 computed in C
from the true plant signals (a port of the kernel's sensor, noise and delay arithmetic). Object
files are inspected with ``nm``: deployment code may import nothing but libm and may hold no
writable (global or static) data.
"""

from __future__ import annotations

import ctypes
import math
import shutil
import subprocess
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from string import Template
from typing import TYPE_CHECKING

import numpy as np

from ..controllers import get
from ..errors import EhstuneError
from ..fileio import atomic_write_text, ensure_dir
from ..sim import noise
from ..sim.sensors import MAX_DELAY
from .codegen import (
    GENERATED_EXTRA_FLAGS,
    LAW_FILES,
    STRICT_FLAGS,
    WRAPPER_FILES,
    c_literal,
    gains_fields,
)

if TYPE_CHECKING:
    from .rig import RigModel

#: libm functions the generated code may call (everything else is inlined or absent).
LIBM_ALLOWED: frozenset[str] = frozenset({"sqrt", "fabs", "fmax", "fmin", "copysign"})


def harness_source(controller: str) -> str:
    """The C test harness for ``controller`` (``templates/ehs_harness.c.in`` filled in)."""
    state = get(controller).state_names
    text = resources.files("ehstune.deploy").joinpath("templates", "ehs_harness.c.in")
    return Template(
        text.read_text("utf-8")
    ).substitute(
        state_out="".join(f"    o[{4 + k}] = ctl->{z};\n" for k, z in enumerate(state)),
        max_delay=str(MAX_DELAY),
        sqrt2=c_literal(math.sqrt(2.0)),  # the constants of ehstune.sim.noise, as literals
        ln2=c_literal(math.log(2.0)),
        half_pi=c_literal(0.5 * math.pi),
        log_poly=_horner("p", "z2", noise.LOG_COEFFS),
        sincos_poly=_horner("c", "z", noise.COS_COEFFS)
        + _horner("s", "z", noise.SIN_COEFFS)[:-2]
        + " * y;\n",
    )


def _horner(var: str, x: str, coeffs: tuple[float, ...]) -> str:
    """C lines of ehstune.sim.noise's Horner scheme in fused multiply-adds: ``var`` =
    fma(c0, x, c1), then fma(var, x, c_k) for the remaining coefficients (highest first)."""
    lines = [f"    {var} = fma({c_literal(coeffs[0])}, {x}, {c_literal(coeffs[1])});\n"]
    lines += [f"    {var} = fma({var}, {x}, {c_literal(c)});\n" for c in coeffs[2:]]
    return "".join(lines)


class BuildError(EhstuneError):
    """gcc (or nm) is missing, or the exported code does not compile cleanly."""


class ObjectsRejected(BuildError):
    """The compiled objects import more than libm or hold writable data: never loaded."""


def _run(cmd: list[str], cwd: Path) -> str:
    try:
        out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.SubprocessError) as err:
        raise BuildError(f"cannot run {cmd[0]}: {err}") from None
    if out.returncode != 0:
        msg = " ".join((out.stderr or out.stdout).split())
        raise BuildError(f"{' '.join(cmd)} failed: {msg[:600]}")
    return out.stdout


def compiler() -> str:
    """The C compiler: ``gcc`` on PATH, or BuildError."""
    cc = shutil.which("gcc")
    if cc is None:
        raise BuildError("gcc not found on PATH (needed to build the exported C code)")
    return cc


def compile_object(src: Path, build: Path, extra: tuple[str, ...] = ()) -> Path:
    """Compile one C file with the strict flags (+ ``extra``) and -fPIC; returns the .o path."""
    obj = build / (src.stem + ".o")
    cmd = [compiler(), *STRICT_FLAGS, *extra, "-fPIC", f"-I{src.parent}", "-c", str(src)]
    _run([*cmd, "-o", str(obj)], build)
    return obj


@dataclass(frozen=True)
class ObjectReport:
    """What ``nm`` says of the deployment objects."""

    undefined: frozenset[str]  # imported symbols
    writable: frozenset[str]  # symbols in .data/.bss (global or static variables)

    @property
    def ok(self) -> bool:
        return self.undefined <= LIBM_ALLOWED and not self.writable


def inspect_objects(objs: list[Path]) -> ObjectReport:
    """Imported symbols and writable data symbols of ``objs`` (via ``nm``)."""
    nm = shutil.which("nm")
    if nm is None:
        raise BuildError("nm not found on PATH (binutils)")
    undefined: set[str] = set()
    defined: set[str] = set()
    writable: set[str] = set()
    for o in objs:
        for line in _run([nm, str(o)], o.parent).splitlines():
            parts = line.split()
            kind, name = (parts[0], parts[1]) if len(parts) == 2 else (parts[1], parts[2])
            if kind == "U":
                undefined.add(name)
            else:
                defined.add(name)
            if kind in "BbDdCGgSs":
                writable.add(name)
    return ObjectReport(frozenset(undefined - defined), frozenset(writable))


def _rejection(obj: ObjectReport) -> str:
    parts = []
    extra = sorted(obj.undefined - LIBM_ALLOWED)
    if extra:
        parts.append(f"imports beyond libm: {', '.join(extra[:8])}")
    if obj.writable:
        parts.append(f"writable data: {', '.join(sorted(obj.writable)[:8])}")
    return "nm rejects the objects (" + "; ".join(parts) + ")"


class NativeController:
    """The exported C controller loaded from a shared library built in ``build``.

    ``src`` holds the four exported C files. Raises :class:`BuildError` when they do not compile
    with the strict flags, and :class:`ObjectsRejected` (before anything is linked or loaded)
    when ``nm`` finds an import beyond libm or writable data.
    """

    def __init__(self, src: str | Path, controller: str, build: str | Path) -> None:
        src, build = Path(src).resolve(), Path(build).resolve()
        ensure_dir(build)
        for name in (*LAW_FILES, *WRAPPER_FILES):
            if not (src / name).is_file():
                raise BuildError(f"{src}: {name} is missing")
        self.state = get(controller).state_names
        driver = atomic_write_text(build / "ehs_harness.c", harness_source(controller))
        law = compile_object(src / "ehs_law.c", build, GENERATED_EXTRA_FLAGS)
        wrapper = compile_object(src / "ehs_controller.c", build)
        self.objects = inspect_objects([law, wrapper])
        if not self.objects.ok:
            raise ObjectsRejected(_rejection(self.objects))
        drv = compile_object(driver, build, (f"-I{src}",))
        lib = build / "libehs_controller.so"
        _run(
            [compiler(), "-shared", "-o", str(lib), str(law), str(wrapper), str(drv), "-lm"], build
        )
        self.controller = controller
        self.fields = gains_fields(controller)
        self._gains_t = type(
            "ehs_gains",
            (ctypes.Structure,),
            {"_fields_": [(f, ctypes.c_double) for f in self.fields]},
        )
        self._lib = ctypes.CDLL(str(lib))
        self._lib.ehs_driver_sizeof_gains.restype = ctypes.c_size_t
        if self._lib.ehs_driver_sizeof_gains() != ctypes.sizeof(self._gains_t):
            raise BuildError("ehs_gains in ehs_controller.h does not match the expected fields")
        self._lib.ehs_driver_run.restype = ctypes.c_int
        self._lib.ehs_driver_run.argtypes = [
            ctypes.POINTER(self._gains_t),
            ctypes.c_long,
            ctypes.POINTER(ctypes.c_double),
            ctypes.POINTER(ctypes.c_double),
        ]
        dp = ctypes.POINTER(ctypes.c_double)
        self._lib.ehs_rig_run.restype = ctypes.c_int
        self._lib.ehs_rig_run.argtypes = [
            ctypes.POINTER(self._gains_t), dp, ctypes.POINTER(ctypes.c_long), ctypes.c_uint64,
            ctypes.c_long, dp, dp,
        ]  # fmt: skip
        self._lib.ehs_driver_speed_constants.restype = ctypes.c_int
        self._lib.ehs_driver_speed_constants.argtypes = [dp]
        self._lib.ehs_rig_normals.restype = None
        self._lib.ehs_rig_normals.argtypes = [ctypes.c_uint64, ctypes.c_long, ctypes.c_long, dp]

    def exported_gains(self) -> dict[str, float]:
        """The values of ``EHS_GAINS_EXPORTED`` in the header, by struct field."""
        g = self._gains_t()
        self._lib.ehs_driver_exported(ctypes.byref(g))
        return {f: float(getattr(g, f)) for f in self.fields}

    def speed_constants(self) -> tuple[float, float] | None:
        """``EHS_SPEED_ALPHA`` and ``EHS_SPEED_FILTER_HZ`` of the header, or None when the
        export carries no speed estimator (its study's speed is not by difference)."""
        out = np.zeros(2)
        dp = ctypes.POINTER(ctypes.c_double)
        if not self._lib.ehs_driver_speed_constants(out.ctypes.data_as(dp)):
            return None
        return float(out[0]), float(out[1])

    def run(self, measurements: np.ndarray, gains: dict[str, float] | None = None) -> np.ndarray:
        """Init with ``gains`` (default: the header's), then one step per row.

        ``measurements`` (n, 8): θ, ω, P1, P2, θd, θ̇d, θ̈d, θd⁽³⁾. Returns (n, 4 + n_state):
        u, u_cmd, s1, s2 and the state after each step. Raises BuildError if init rejects the
        gains.
        """
        vals = self.exported_gains() if gains is None else gains
        g = self._gains_t(**{f: float(vals[f]) for f in self.fields})
        x = np.ascontiguousarray(measurements, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 8:
            raise ValueError(f"measurements must have shape (n, 8), got {x.shape}")
        y = np.zeros((x.shape[0], 4 + len(self.state)))
        rc = self._lib.ehs_driver_run(
            ctypes.byref(g),
            x.shape[0],
            x.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
            y.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
        )
        if rc != 0:
            raise BuildError(f"ehs_controller_init rejected the gains (code {rc})")
        return y

    def run_rig(
        self, truth: np.ndarray, rig: RigModel, gains: dict[str, float] | None = None
    ) -> np.ndarray:
        """Init with ``gains`` (default: the header's), then one step per row of the TRUE plant
        signals, measured and delayed in C by the harness's port of the sensor models.

        ``truth`` (n, 8): true θ, ω, P1, P2 at t_k, then θd, θ̇d, θ̈d, θd⁽³⁾. Returns
        (n, 4 + n_state + 5): as :meth:`run`, then :data:`ehstune.deploy.rig.RIG_OUTPUTS` (the
        acting command and the measurements the law read).
        """
        vals = self.exported_gains() if gains is None else gains
        g = self._gains_t(**{f: float(vals[f]) for f in self.fields})
        x = np.ascontiguousarray(truth, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 8:
            raise ValueError(f"truth must have shape (n, 8), got {x.shape}")
        sp, ip = rig.c_params()
        sp = np.ascontiguousarray(sp, dtype=np.float64)
        ipc = (ctypes.c_long * 4)(*(int(v) for v in ip))
        y = np.zeros((x.shape[0], 4 + len(self.state) + 5))
        dp = ctypes.POINTER(ctypes.c_double)
        rc = self._lib.ehs_rig_run(
            ctypes.byref(g), sp.ctypes.data_as(dp), ipc, ctypes.c_uint64(rig.key), x.shape[0],
            x.ctypes.data_as(dp), y.ctypes.data_as(dp),
        )  # fmt: skip
        if rc != 0:
            why = {1: "delay out of range", 2: "ehs_speed_init rejected alpha or Ts",
                   3: "speed by difference, but the export has no speed estimator"}  # fmt: skip
            raise BuildError(f"ehs_rig_run: {why.get(rc, f'ehs_controller_init code {rc}')}")
        return y

    def normals(self, key: int, start: int, n: int) -> np.ndarray:
        """Normals ``start`` … ``start + n − 1`` of noise stream ``key`` by the harness's C port
        of :mod:`ehstune.sim.noise` (for tests)."""
        out = np.zeros(n)
        self._lib.ehs_rig_normals(
            ctypes.c_uint64(key), start, n, out.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        )
        return out
