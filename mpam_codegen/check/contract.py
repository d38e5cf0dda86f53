"""The C contract under the user's compiler flags and under the sanitizers (docs/verify.md).

Every emitted pair is compiled with ``targets/host/contract.c`` (which reads and writes bit
patterns only, so ``-ffast-math`` cannot change what it sees) once per flag set of
:data:`FLAG_SETS`, and once with ASan + UBSan including ``float-divide-by-zero`` and
``float-cast-overflow``.  Each build is fed the bad inputs of the contract (NaN with any sign or
payload, signalling NaN, +-Inf, -0, subnormals of either sign, values just outside the range,
huge values) and a sample of the range; for an end-effector, tiny, huge, zero, subnormal, NaN
and infinite values in every position of a pressure triple and of a tip.  The statuses must be
those of the contract (docs/contract.md, docs/effector.md) and every output finite.
"""
from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mpam_codegen.spec import contract as C
from mpam_codegen.targets import host, runner

#: The flag sets a user may compile the scene with: (tag, flags).
FLAG_SETS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("O0", ("-O0",)),
    ("Os", ("-Os",)),
    ("O2", ("-O2",)),
    ("O3", ("-O3",)),
    ("flto", ("-O2", "-flto")),
    ("fast_math", ("-O2", "-ffast-math")),
    ("fp_contract", ("-O2", "-mfma", "-ffp-contract=fast")),
    ("O3_fast_lto", ("-O3", "-ffast-math", "-flto", "-mfma")),
)
SANITIZE_TAG = "asan_ubsan"


def _macro(header: str, name: str) -> float | None:
    m = re.search(r"^#define\s+" + re.escape(name) + r"\s+([-+0-9.eExXpPa-fA-F]+?)[fF]?\s*(/\*.*)?$", header,
                  flags=re.M)
    if m is None:
        return None
    lit = m.group(1)
    return float.fromhex(lit) if "x" in lit.lower() else float(lit)


class _Real:
    """Bit patterns and values of the scene's real type."""

    def __init__(self, real: str):
        self.real = real
        self.ft, self.ut = (np.float32, np.uint32) if real == "float" else (np.float64, np.uint64)
        self.digits = 8 if real == "float" else 16

    def bits(self, x) -> int:
        return int(np.array([x], dtype=self.ft).view(self.ut)[0])

    def value(self, b: int) -> float:
        return float(np.array([b], dtype=self.ut).view(self.ft)[0])

    def hex(self, b: int) -> str:
        return f"{b:0{self.digits}x}"

    def specials(self) -> list[int]:
        """NaNs (quiet, signalling, either sign, payloads), +-Inf, +-0, subnormals, extremes."""
        if self.real == "float":
            return [0x7FC00000, 0xFFC00000, 0x7F800001, 0x7FA00000, 0xFF800001, 0x7FFFFFFF, 0xFFFFFFFF,
                    0x7F800000, 0xFF800000, 0x00000000, 0x80000000, 0x00000001, 0x80000001, 0x007FFFFF,
                    0x807FFFFF, 0x00800000, 0x80800000, 0x7F7FFFFF, 0xFF7FFFFF]
        return [0x7FF8000000000000, 0xFFF8000000000000, 0x7FF0000000000001, 0x7FF4000000000000,
                0xFFF0000000000001, 0x7FFFFFFFFFFFFFFF, 0xFFFFFFFFFFFFFFFF, 0x7FF0000000000000,
                0xFFF0000000000000, 0, 0x8000000000000000, 1, 0x8000000000000001, 0x000FFFFFFFFFFFFF,
                0x800FFFFFFFFFFFFF, 0x0010000000000000, 0x8010000000000000, 0x7FEFFFFFFFFFFFFF,
                0xFFEFFFFFFFFFFFFF]

    def near(self, x: float, k: int = 2) -> list[int]:
        """The bit patterns of x and k neighbours on each side."""
        v = self.ft(x)
        out, lo, hi = [self.bits(v)], v, v
        for _ in range(k):
            lo, hi = np.nextafter(lo, self.ft(-np.inf)), np.nextafter(hi, self.ft(np.inf))
            out += [self.bits(lo), self.bits(hi)]
        return out

    def finite(self, b: int) -> bool:
        return bool(np.isfinite(self.value(b)))


def actuator_inputs(header: str, name: str, real: str, n_sample: int = 4000, seed: int = 1):
    """(forward bit patterns, inverse bit patterns) of the checks, bad inputs first."""
    R, NAME = _Real(real), name.upper()
    p_min, p_max, p_c = (_macro(header, f"{NAME}_{k}") for k in ("P_MIN", "P_MAX", "P_C"))
    fwd = R.specials() + R.near(p_min) + R.near(p_max) + R.near(p_c) + [
        R.bits(x) for x in (-1.0, -p_max, 1e8, 1e30, -1e30, 2 * p_max, 1e-30, -1e-30, 1e-40, -1e-40)]
    rng = np.random.default_rng(seed)
    sample = np.concatenate([np.linspace(p_min, p_max, n_sample // 2),
                             rng.uniform(p_min, p_max, n_sample // 4),
                             p_c + np.linspace(-1, 1, n_sample // 4) * max(p_c * 1e-3, 1.0)])
    fwd += [R.bits(x) for x in sample if np.isfinite(x)]
    inv: list[int] = []
    dl_min, dl_max = _macro(header, f"{NAME}_DL_MIN"), _macro(header, f"{NAME}_DL_MAX")
    if dl_min is not None and dl_max is not None:
        inv = R.specials() + R.near(dl_min) + R.near(dl_max) + R.near(0.0) + [
            R.bits(x) for x in (-1.0, 1.0, 1e30, -1e30, 1e-30, -1e-30, 2 * dl_min, 1e-3)]
        inv += [R.bits(x) for x in np.linspace(dl_min, dl_max, n_sample // 2)]
    return fwd, inv


def expected_forward(R: _Real, b: int, p_min: float, p_max: float) -> int:
    x = R.value(b)
    if not np.isfinite(x):
        return C.NOT_FINITE
    if x < R.ft(p_min):
        return C.BELOW_RANGE
    if x > R.ft(p_max):
        return C.ABOVE_RANGE
    return C.OK


def expected_inverse(R: _Real, b: int, dl_min: float, dl_max: float) -> int:
    x = R.value(b)
    if not np.isfinite(x):
        return C.NOT_FINITE
    if x < R.ft(dl_min) or x > R.ft(dl_max):
        return C.UNREACHABLE
    return C.OK


@dataclass
class BuildCheck:
    """What one build (a flag set, or the sanitizers) did with the inputs."""

    tag: str
    flags: tuple
    inputs: int = 0
    status_wrong: int = 0  # forward or inverse returned another status than the contract's
    nonfinite: int = 0  # an output was NaN or Inf
    out_of_range: int = 0  # an inverse pressure outside [P_MIN, P_MAX]
    findings: str = ""  # sanitizer report (first lines), or a crash
    examples: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.status_wrong or self.nonfinite or self.out_of_range or self.findings)


def _run(exe: Path, lines: list[str], sanitizer: bool) -> tuple[list[str], str]:
    try:
        res = runner.run([str(exe)], input="".join(lines), timeout=600, sanitizer=sanitizer)
    except runner.Timeout as exc:
        return [], f"timeout: {exc}"
    bad = ""
    if res.returncode != 0 or res.stderr.strip():
        bad = (f"exit {res.returncode}: " + " | ".join(res.stderr.strip().splitlines()[:6]))[:1200]
    return res.stdout.splitlines(), bad


def _check_actuator(exe: Path, tag: str, flags, header: str, name: str, real: str, sanitizer: bool) -> BuildCheck:
    R, NAME = _Real(real), name.upper()
    fwd, inv = actuator_inputs(header, name, real)
    p_min, p_max = _macro(header, f"{NAME}_P_MIN"), _macro(header, f"{NAME}_P_MAX")
    dl_min, dl_max = _macro(header, f"{NAME}_DL_MIN"), _macro(header, f"{NAME}_DL_MAX")
    lines = [f"f {R.hex(b)}\n" for b in fwd] + [f"i {R.hex(b)}\n" for b in inv]
    out, bad = _run(exe, lines, sanitizer)
    chk = BuildCheck(tag, tuple(flags), len(lines), findings=bad)
    if bad:
        return chk
    if len(out) != len(lines):
        chk.findings = f"{len(lines)} inputs, {len(out)} output lines"
        return chk
    for b, line in zip(fwd, out[:len(fwd)]):
        tok = line.split()
        want = expected_forward(R, b, p_min, p_max)
        if int(tok[1]) != want:
            chk.status_wrong += 1
            if len(chk.examples) < 5:
                chk.examples.append(f"forward({R.value(b)!r} = 0x{R.hex(b)}): status {tok[1]}, contract {want}")
        if tok[3] != "1":
            chk.nonfinite += 1
            if len(chk.examples) < 5:
                chk.examples.append(f"forward({R.value(b)!r} = 0x{R.hex(b)}): a non-finite output")
    for b, line in zip(inv, out[len(fwd):]):
        tok = line.split()
        want = expected_inverse(R, b, dl_min, dl_max)
        if int(tok[1]) != want:
            chk.status_wrong += 1
            if len(chk.examples) < 5:
                chk.examples.append(f"inverse({R.value(b)!r} = 0x{R.hex(b)}): status {tok[1]}, contract {want}")
        if tok[2] != "1":
            chk.nonfinite += 1
            if len(chk.examples) < 5:
                chk.examples.append(f"inverse({R.value(b)!r} = 0x{R.hex(b)}): p_i not finite")
        else:
            p = R.value(int(tok[3], 16))
            if not (R.ft(p_min) <= p <= R.ft(p_max)):
                chk.out_of_range += 1
                if len(chk.examples) < 5:
                    chk.examples.append(f"inverse({R.value(b)!r}): p_i = {p!r} outside [P_MIN, P_MAX]")
    return chk


def effector_inputs(header: str, name: str, real: str) -> tuple[list, list]:
    """Pressure triples and tips with the bad values in every position (bit patterns)."""
    R, NAME = _Real(real), name.upper()
    p_min, p_max = _macro(header, f"{NAME}_P_MIN"), _macro(header, f"{NAME}_P_MAX")
    bound = _macro(header, f"{NAME}_TIP_BOUND")
    nan, inf = R.bits(np.nan), R.bits(np.inf)
    sub, tiny, huge = R.specials()[11], R.bits(1e-30), R.bits(1e30)
    neg = lambda b: b | (1 << (8 * (4 if real == "float" else 8) - 1))  # noqa: E731
    pv = [nan, R.specials()[2], inf, neg(inf), 0, neg(0), sub, neg(sub), tiny, neg(tiny), huge, R.bits(p_max),
          R.bits((p_min + p_max) / 2), R.specials()[17]]
    fwd = list(itertools.product(pv, repeat=3))
    inv: list = []
    if bound is not None:
        z = 0.9 * bound / 1.5  # a coordinate of the size of the workspace
        tv = [nan, inf, neg(inf), 0, neg(0), sub, neg(sub), tiny, neg(tiny), R.bits(1e-20), huge, neg(huge),
              R.bits(z), R.bits(-z / 7), R.bits(2 * bound), R.specials()[17]]
        inv = list(itertools.product(tv, repeat=3))
    return fwd, inv


def _check_effector(exe: Path, tag: str, flags, header: str, name: str, real: str, sanitizer: bool) -> BuildCheck:
    R, NAME = _Real(real), name.upper()
    fwd, inv = effector_inputs(header, name, real)
    p_min, p_max = _macro(header, f"{NAME}_P_MIN"), _macro(header, f"{NAME}_P_MAX")
    bound = _macro(header, f"{NAME}_TIP_BOUND")
    lines = [f"f {' '.join(R.hex(b) for b in t)}\n" for t in fwd] + [f"i {' '.join(R.hex(b) for b in t)}\n"
                                                                      for t in inv]
    out, bad = _run(exe, lines, sanitizer)
    chk = BuildCheck(tag, tuple(flags), len(lines), findings=bad)
    if bad:
        return chk
    if len(out) != len(lines):
        chk.findings = f"{len(lines)} inputs, {len(out)} output lines"
        return chk

    def note(msg):
        if len(chk.examples) < 5:
            chk.examples.append(msg)

    for t, line in zip(fwd, out[:len(fwd)]):
        tok = line.split()
        want = max(expected_forward(R, b, p_min, p_max) for b in t)
        vals = tuple(R.value(b) for b in t)
        if int(tok[1]) != want:
            chk.status_wrong += 1
            note(f"forward{vals}: status {tok[1]}, contract {want}")
        if tok[2] != "1":
            chk.nonfinite += 1
            note(f"forward{vals}: a non-finite output")
    for t, line in zip(inv, out[len(fwd):]):
        tok = line.split()
        vals = tuple(R.value(b) for b in t)
        st = int(tok[1])
        if not all(np.isfinite(vals)):
            ok = st == C.NOT_FINITE
        elif any(abs(v) > R.ft(bound) for v in vals):
            ok = st == C.UNREACHABLE
        else:
            ok = st in (C.OK, C.UNREACHABLE)
        if not ok:
            chk.status_wrong += 1
            note(f"inverse{vals}: status {st}")
        if tok[2] != "1":
            chk.nonfinite += 1
            note(f"inverse{vals}: a non-finite pressure")
        else:
            ps = [R.value(int(x, 16)) for x in tok[3:6]]
            if not all(R.ft(p_min) <= p <= R.ft(p_max) for p in ps):
                chk.out_of_range += 1
                note(f"inverse{vals}: pressures {ps} outside [P_MIN, P_MAX]")
    return chk


def check_pair(name: str, gen_dir: Path, work: Path, *, kind: str = "actuator", log=print,
               flag_sets=FLAG_SETS, sanitize: bool = True) -> list[BuildCheck]:
    """Every flag set, then the sanitizers: one :class:`BuildCheck` each."""
    gen_dir, work = Path(gen_dir), Path(work)
    header = (gen_dir / f"{name}.h").read_text()
    m = re.search(rf"typedef\s+(float|double)\s+{re.escape(name)}_real\s*;", header)
    real = m.group(1) if m else "float"
    check = _check_effector if kind == "effector" else _check_actuator
    sets = list(flag_sets) + ([(SANITIZE_TAG, ("-O1", *host.SANITIZE_FLOAT))] if sanitize else [])
    out = []
    for tag, flags in sets:
        exe = host.build_contract(name, gen_dir, work, flags, tag, kind=kind)
        chk = check(exe, tag, flags, header, name, real, sanitizer=tag == SANITIZE_TAG)
        log(f"[{name}] contract, {' '.join(flags)}: {chk.inputs} inputs, "
            + ("clean" if chk.ok else f"{chk.status_wrong} wrong statuses, {chk.nonfinite} non-finite, "
               f"{chk.out_of_range} out of range{', ' + chk.findings if chk.findings else ''}"))
        out.append(chk)
    return out


__all__ = ["FLAG_SETS", "BuildCheck", "check_pair", "actuator_inputs", "effector_inputs"]
