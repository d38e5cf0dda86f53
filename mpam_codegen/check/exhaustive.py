"""Every float, not a grid: the emitted C of a float actuator scene swept input by input (docs/verify.md).

The float build ``<name>`` and a double ``newton`` build of the same actuator, ``<name>_dref``
(every field, an inverse), are linked into one executable (``targets/host/sweep.c``).  The
reference build is first checked against the mpmath reference on the scene's grid
(:func:`mpam_codegen.physics.lookup.reference_at`, at most :data:`REF_TOL`).  Then, for every
float pressure in ``[P_MIN, P_MAX]`` (``stride = 1``; a sampled sweep takes every stride-th
one), split across ``os.cpu_count()`` worker processes started through the runner:

* per field, max |y - y_ref| / max |y_ref| (the normalized error of MODEL.md section 9, over
  every float instead of a grid);
* monotonicity of dl and beta over every pair of consecutive floats (count, worst in ulp);
* the round trip ``inverse(forward(p).dl)`` (status OK, and the forward of the pressure it
  returns lands within the scene's budget of dl);
* the emitted forward's own dl extremes (DL_MIN, DL_MAX must be those);
* and, over every float displacement in ``[DL_MIN, DL_MAX]``, the inverse's status and its
  monotonicity.

Results are cached (``~/.cache/mpam_codegen/sweep``) under a hash of the pair's code (comments
stripped: the header's own error block does not change the code), the reference pair, the
sweep's C, the compiler's version and the sweep's parameters: the build and ``verify`` share a
result when they sweep the same code.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mpam_codegen.check.accuracy import errors as field_errors
from mpam_codegen.check.accuracy import pressure_grid
from mpam_codegen.check import effector as check_effector
from mpam_codegen.emit.actuator import emit_scene, write
from mpam_codegen.emit.effector import emit_effector
from mpam_codegen.emit.effector import write as write_effector
from mpam_codegen.physics import effector as ef
from mpam_codegen.physics.lookup import reference_at
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import FIELDS, Scene
from mpam_codegen.targets import host, runner
from mpam_codegen.tiers import make_tier

#: The double reference build must agree with the mpmath reference to this (normalized, every field).
REF_TOL = 1e-12
#: Chunks per worker (smaller chunks: better balance and more frequent progress).
CHUNKS_PER_WORKER = 6
#: Seconds between progress lines.
PROGRESS_EVERY = 10.0
#: The inverse's search evaluates the tier's forward eight times a call: the surrogate's inverse is swept at
#: every float, newton's (a Newton solve each time) at every 8th, generic's (a rootfinder) at every 256th.
INVERSE_STRIDE = {"surrogate": 1, "newton": 8, "generic": 256}
#: Bump when the meaning of a cached result changes.
SWEEP_VERSION = 1


def _cache_dir() -> Path | None:
    """``$MPAM_CODEGEN_CACHE/sweep`` (default ``~/.cache/mpam_codegen/sweep``); ``MPAM_CODEGEN_SWEEP_CACHE=off``
    (or the whole cache off) sweeps again."""
    if os.environ.get("MPAM_CODEGEN_SWEEP_CACHE", "") in ("0", "off"):
        return None
    d = os.environ.get("MPAM_CODEGEN_CACHE", str(Path.home() / ".cache" / "mpam_codegen"))
    return None if d in ("", "0", "off") else Path(d) / "sweep"


# ----------------------------------------------------------------------------- float keys
def key(x: float) -> int:
    """Order key of a float32 (``sweep.c`` key()): integers in the order of the reals."""
    b = int(np.array([x], dtype=np.float32).view(np.uint32)[0])
    return -(b & 0x7FFFFFFF) if b & 0x80000000 else b


def from_key(k: int) -> float:
    b = k if k >= 0 else ((-k) | 0x80000000)
    return float(np.array([b], dtype=np.uint32).view(np.float32)[0])


def _hexf(tok: str) -> float:
    return float.fromhex(tok)


# ----------------------------------------------------------------------------- results
@dataclass
class SweepResult:
    """What one sweep found (normalized errors; counts over the inputs swept)."""

    scene: str
    stride: int
    n: int  # pressures evaluated
    p_lo: float
    p_hi: float
    errors: dict  # field -> normalized error (max |y - y_ref| / max |y_ref|)
    error_at: dict  # field -> the pressure of the max
    ref_max: dict  # field -> max |y_ref|
    mono: dict  # field -> [violations, worst ulp, pressure at worst]
    status_bad: int = 0
    nonfinite: int = 0
    stage_mismatch: int = 0
    rt: dict | None = None  # {"not_ok", "over", "max", "at"} (max normalized by max |dl_ref|)
    dl_range: list | None = None  # [min dl, p at min, max dl, p at max] of the emitted forward
    inv: dict | None = None  # {"n", "not_ok", "nonfinite", "viol", "worst", "at", "lo", "hi"}
    ref_errors: dict = field(default_factory=dict)  # the reference build against mpmath, on the grid
    ref_grid: int = 0
    workers: int = 1
    seconds: float = 0.0
    cached: bool = False

    @property
    def exhaustive(self) -> bool:
        return self.stride == 1

    @property
    def ref_error(self) -> float:
        return max(self.ref_errors.values()) if self.ref_errors else 0.0

    def bound(self, f: str) -> float:
        """A bound of field f's normalized error against the exact solution over the inputs swept:
        the sweep's max against the double build plus that build's own (grid-measured) error."""
        return self.errors[f] + self.ref_errors.get(f, 0.0)

    def to_json(self) -> str:
        d = asdict(self)
        d.pop("cached")
        return json.dumps(d)

    @classmethod
    def from_json(cls, text: str) -> "SweepResult":
        return cls(**json.loads(text))


def reference_scene(scene: Scene) -> Scene:
    """The double ``newton`` build of the same actuator: every field, on the host (no inverse: the sweep
    compares the float inverse with the float forward and the physics' directions)."""
    sc = scene.changed("outputs", fields=list(FIELDS), inverse=False)
    sc = sc.changed("target", real="double", tier="newton", mcu="host")
    return sc.changed(name=f"{scene.name}_dref")


def reference_emission(scene: Scene, model: Model):
    """The reference build's emitted pair (in memory): a double ``newton`` build of the same actuator."""
    rs = reference_scene(scene)
    return emit_scene(rs, model, make_tier(rs, model))


def build_reference(scene: Scene, model: Model, work: Path, log=print, em=None) -> tuple[Path, dict, int]:
    """Emit the reference build (``em``, default :func:`reference_emission`) into ``work/ref``, check it
    against mpmath on the scene's grid.

    Returns (its folder, its normalized error per field, grid size); raises RuntimeError if a
    field is above :data:`REF_TOL`.
    """
    rs = reference_scene(scene)
    em = em if em is not None else reference_emission(scene, model)
    gen = work / "ref"
    write(em, gen)
    exe = host.build_harness(rs.name, gen, work / "ref_build")
    p = pressure_grid(scene, model)  # the float scene's grid: the reference solves it once for both
    rows = host.as_arrays(host.run_forward(exe, p))
    errs = field_errors(rows, reference_at(model, p), FIELDS)
    worst = max(errs, key=errs.get)
    if errs[worst] > REF_TOL:
        raise RuntimeError(f"{rs.name}: the double reference build is {errs[worst]:.2g} off the mpmath reference "
                           f"on {worst} (> {REF_TOL:g}): it cannot check a float build")
    log(f"[{scene.name}] reference build {rs.name} (double newton) checked against mpmath: max {errs[worst]:.2g} "
        f"on {len(p):,} pressures")
    return gen, errs, len(p)


def _strip_comments(text: str) -> str:
    return re.sub(r"/\*.*?\*/", "", text, flags=re.S)


def _macro(header: str, name: str) -> float | None:
    m = re.search(r"^#define\s+" + re.escape(name) + r"\s+([-+0-9.eExXpPa-fA-F]+?)[fF]?\s*(/\*.*)?$", header,
                  flags=re.M)
    if m is None:
        return None
    lit = m.group(1)
    return float.fromhex(lit) if "x" in lit.lower() else float(lit)


def _compiler() -> str:
    try:
        r = runner.run([host.TARGET.cc, "--version"], timeout=20)
        return (r.stdout or "").splitlines()[0] if r.stdout else ""
    except (runner.ToolMissing, runner.Timeout):
        return "missing"


def _cache_key(scene: Scene, gen_dir: Path, stride: int, rt_budget: float, ref_em) -> str:
    """What a sweep's result depends on: the swept pair and the reference build's pair (their C, comments
    stripped: the same code sweeps the same), the harness, this module, the flags and the compiler.
    Not the package's other sources: an edit that leaves both pairs' C alone keeps the result."""
    h = hashlib.sha256()
    name = scene.name
    for suffix in (".h", ".c"):
        h.update(_strip_comments((Path(gen_dir) / f"{name}{suffix}").read_text()).encode())
    h.update(_strip_comments(ref_em.header).encode())
    h.update(_strip_comments(ref_em.source).encode())
    h.update((host.TARGET.folder / "sweep.c").read_bytes())
    h.update(repr(sorted(reference_scene(scene).to_dict().items())).encode())
    h.update(Path(__file__).read_bytes())
    h.update(f"{SWEEP_VERSION}|{stride}|{rt_budget!r}|{' '.join(host.TARGET.flags())}|{_compiler()}".encode())
    return h.hexdigest()[:32]


def _chunks(lo: int, hi: int, parts: int, stride: int) -> list[tuple[int, int]]:
    """[lo, hi] cut into abutting (k_lo, k_hi) pieces on the stride's lattice (each k_lo = previous k_hi)."""
    steps = (hi - lo) // stride
    parts = max(1, min(parts, steps))
    edges = [lo + (steps * i // parts) * stride for i in range(parts)] + [hi]
    return [(edges[i], edges[i + 1]) for i in range(parts) if edges[i + 1] > edges[i]] or [(lo, hi)]


def _run_pool(exe: Path, jobs: list[tuple[str, list[str], int]], workers: int, log, label: str, total: int):
    """Run the chunks on ``workers`` threads (each waits on one process); results in job order."""
    out: list = [None] * len(jobs)
    done_n, t0, last = 0, time.monotonic(), time.monotonic()
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(host.run_sweep, exe, args, timeout=7200.0): i for i, (_, args, _) in enumerate(jobs)}
        for fut in as_completed(futs):
            i = futs[fut]
            out[i] = fut.result()
            done_n += jobs[i][2]
            now = time.monotonic()
            if now - last >= PROGRESS_EVERY or done_n == total:
                last = now
                log(f"{label}: {100.0 * done_n / total:.0f} % ({done_n:,} of {total:,} inputs), {now - t0:.0f} s")
    return out


def _parse_forward(parts: list[list[list[str]]]) -> dict:
    acc: dict = {"n": 0, "status": [0, None], "nonfinite": [0, None], "stage": [0, None], "err": {}, "mono": {},
                 "rt": None, "dl": None}
    for recs in parts:
        for r in recs:
            tag = r[0]
            if tag == "n":
                acc["n"] += int(r[1])
            elif tag in ("status", "nonfinite", "stage"):
                c = int(r[1])
                if c and acc[tag][1] is None:
                    acc[tag][1] = _hexf(r[2])
                acc[tag][0] += c
            elif tag == "err":
                e, at, mx = _hexf(r[2]), _hexf(r[3]), _hexf(r[4])
                cur = acc["err"].setdefault(r[1], [0.0, 0.0, 0.0])
                if e > cur[0]:
                    cur[0], cur[1] = e, at
                cur[2] = max(cur[2], mx)
            elif tag == "mono":
                c, w, at = int(r[2]), int(r[3]), _hexf(r[4])
                cur = acc["mono"].setdefault(r[1], [0, 0, 0.0])
                cur[0] += c
                if w > cur[1]:
                    cur[1], cur[2] = w, at
            elif tag == "rt":
                cur = acc["rt"] or [0, 0, 0.0, 0.0]
                cur[0] += int(r[1])
                cur[1] += int(r[2])
                e = _hexf(r[3])
                if e > cur[2] or e != e:
                    cur[2], cur[3] = e, _hexf(r[4])
                acc["rt"] = cur
            elif tag == "dl":
                lo, lo_at, hi, hi_at = (_hexf(x) for x in r[1:5])
                cur = acc["dl"]
                if cur is None:
                    acc["dl"] = [lo, lo_at, hi, hi_at]
                else:
                    if lo < cur[0]:
                        cur[0], cur[1] = lo, lo_at
                    if hi > cur[2]:
                        cur[2], cur[3] = hi, hi_at
    return acc


def _parse_inverse(parts: list[list[list[str]]]) -> dict:
    acc = {"n": 0, "not_ok": 0, "not_ok_at": None, "nonfinite": 0, "viol": 0, "worst": 0, "at": 0.0}
    for recs in parts:
        for r in recs:
            if r[0] == "n":
                acc["n"] += int(r[1])
            elif r[0] == "status":
                if int(r[1]) and acc["not_ok_at"] is None:
                    acc["not_ok_at"] = _hexf(r[2])
                acc["not_ok"] += int(r[1])
            elif r[0] == "nonfinite":
                acc["nonfinite"] += int(r[1])
            elif r[0] == "inv":
                acc["viol"] += int(r[1])
                if int(r[2]) > acc["worst"]:
                    acc["worst"], acc["at"] = int(r[2]), _hexf(r[3])
    return acc


def inverse_stride(tier: str | None) -> int:
    """:data:`INVERSE_STRIDE` of a tier's name (``newton:2`` is a newton); 1 when unknown."""
    return INVERSE_STRIDE.get((tier or "").partition(":")[0], 1)


def sweep(scene: Scene, model: Model, gen_dir: Path, work: Path, *, stride: int = 1, workers: int | None = None,
          log=print, use_cache: bool = True, stride0: int | None = None, tier: str | None = None) -> SweepResult:
    """Sweep the float pair ``gen_dir/<name>.{h,c}`` (every float when ``stride = 1``); see the module doc.

    ``stride0``: the stride below P_C and of the inverse when they should differ from the contact
    stage's (a sampled sweep: every float in contact, every stride0-th elsewhere).
    """
    stride0 = stride if stride0 is None else stride0
    stride_i = stride0 * inverse_stride(tier)
    if scene.target.real != "float":
        raise ValueError(f"{scene.name}: an exhaustive sweep is for float builds (real = {scene.target.real!r})")
    name, NAME = scene.name, scene.name.upper()
    gen_dir, work = Path(gen_dir), Path(work)
    header = (gen_dir / f"{name}.h").read_text()
    budget = scene.target.max_error
    c = model.const
    ends = [scene.range.p_min, scene.range.p_max] + ([c.P_c] if scene.range.p_min < c.P_c < scene.range.p_max else [])
    dl_scale = float(np.max(np.abs(model.forward(np.array(ends, float))["dl"])))
    rt_abs = budget * dl_scale
    cache = _cache_dir() if use_cache else None
    ref_em = reference_emission(scene, model)
    ck = _cache_key(scene, gen_dir, (stride * 1_000_003 + stride0) * 1_000_003 + stride_i, rt_abs, ref_em)
    if cache is not None and (cache / f"{ck}.json").is_file():
        res = SweepResult.from_json((cache / f"{ck}.json").read_text())
        res.cached = True
        log(f"[{name}] {'exhaustive' if stride == stride0 == 1 else 'sampled'} sweep: unchanged code, result from the cache "
            f"({ck[:12]}; it took {res.seconds:.0f} s on {res.workers} workers)")
        return res
    t0 = time.monotonic()
    workers = workers or os.cpu_count() or 1
    ref_dir, ref_errs, ref_n = build_reference(scene, model, work, log, em=ref_em)
    rs = reference_scene(scene)
    exe = host.build_sweep(name, gen_dir, rs.name, ref_dir, work / "sweep")
    p_lo = float(np.float32(_macro(header, f"{NAME}_P_MIN")))
    p_hi = float(np.float32(_macro(header, f"{NAME}_P_MAX")))
    k_lo, k_hi = key(p_lo), key(p_hi)
    # contact floats cost more (newton) than stage-0 ones: cut each stage into its own chunks
    pc = _macro(header, f"{NAME}_P_C")
    cuts, strides = [k_lo, k_hi], [stride0]
    if pc is not None and p_lo < pc < p_hi:
        kc = key(pc)
        kc = k_lo + ((kc - k_lo) // stride0) * stride0
        if k_lo < kc < k_hi:
            cuts, strides = [k_lo, kc, k_hi], [stride0, stride]
    elif pc is not None and pc <= p_lo:
        strides = [stride]
    jobs = []
    nparts = workers * CHUNKS_PER_WORKER
    for a, b, st in zip(cuts[:-1], cuts[1:], strides):
        for lo, hi in _chunks(a, b, nparts // (len(cuts) - 1), st):
            seeded = lo != k_lo
            jobs.append(("f", [("+f" if seeded else "f"), str(lo), str(hi), str(st), repr(rt_abs)],
                         (hi - lo) // st + (0 if seeded else 1)))
    total = sum(j[2] for j in jobs)
    what = ("exhaustive" if stride == stride0 == 1 else
            f"sampled (every float in contact, 1 in {stride0} below P_C and of the inverse)")
    log(f"[{name}] {what} sweep of the forward: {total:,} floats in [{p_lo:g}, {p_hi:g}] Pa on {workers} workers ...")
    fwd = _parse_forward(_run_pool(exe, jobs, workers, log, f"[{name}] forward", total))
    errs, at, rmax = {}, {}, {}
    for f, (e, a, mx) in fwd["err"].items():
        errs[f] = e / mx if mx > 0 else e
        at[f], rmax[f] = a, mx
    res = SweepResult(name, max(stride, stride0), fwd["n"], p_lo, p_hi, errs, at, rmax, fwd["mono"],
                      status_bad=fwd["status"][0], nonfinite=fwd["nonfinite"][0], stage_mismatch=fwd["stage"][0],
                      dl_range=fwd["dl"], ref_errors=ref_errs, ref_grid=ref_n, workers=workers)
    if fwd["rt"] is not None:
        rt = fwd["rt"]
        scale = rmax.get("dl", dl_scale) or 1.0
        res.rt = {"not_ok": rt[0], "over": rt[1], "max": rt[2] / scale, "at": rt[3]}
    dmin, dmax = _macro(header, f"{NAME}_DL_MIN"), _macro(header, f"{NAME}_DL_MAX")
    if scene.outputs.inverse and dmin is not None and dmax is not None:
        ka, kb = key(dmin), key(dmax)
        jobs = []
        rising = bool(model.has_contact and float(np.diff(model.forward(
            np.array([max(c.P_c, scene.range.p_min), scene.range.p_max]))["dl"])[0]) > 0)
        contact = "1" if rising else "-1"
        for lo, hi in _chunks(ka, kb, nparts, stride_i):
            seeded = lo != ka
            jobs.append(("i", [("+i" if seeded else "i"), str(lo), str(hi), str(stride_i), contact],
                         (hi - lo) // stride_i + (0 if seeded else 1)))
        total = sum(j[2] for j in jobs)
        log(f"[{name}] {what} sweep of the inverse: {total:,} floats in [DL_MIN, DL_MAX] = [{dmin:.9g}, {dmax:.9g}] m"
            + (f" (every {stride_i}th: the {tier} tier's inverse evaluates its forward eight times a call)"
               if stride_i > stride0 else "") + " ...")
        inv = _parse_inverse(_run_pool(exe, jobs, workers, log, f"[{name}] inverse", total))
        inv["lo"], inv["hi"] = float(np.float32(dmin)), float(np.float32(dmax))
        inv["stride"] = stride_i
        res.inv = inv
    res.seconds = time.monotonic() - t0
    log(f"[{name}] {what} sweep done in {res.seconds:.0f} s")
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        tmp = cache / f"{ck}.{os.getpid()}.tmp"
        try:
            tmp.write_text(res.to_json())
            os.replace(tmp, cache / f"{ck}.json")
        except OSError:
            tmp.unlink(missing_ok=True)
    return res


# ============================================================================ end-effector
#: The double end-effector reference must agree with the mpmath reference to this (its grid, every output).
EFF_REF_TOL = 1e-11


def effector_reference_scene(eff):
    """The double ``newton`` build of the same end-effector (on the host)."""
    sc = eff.changed("target", real="double", tier="newton", mcu="host")
    return sc.changed(name=f"{eff.name}_dref")


def build_effector_reference(eff, work: Path, log=print, n: int = 7) -> tuple[Path, float]:
    """Emit the double end-effector into ``work/eref`` and check it against mpmath on an n^3 grid."""
    rs = effector_reference_scene(eff)
    m = ef.EffectorModel(rs)
    acts = [emit_scene(sc, mm, make_tier(sc, mm)) for sc, mm in zip(m.scenes, m.models)]
    em = emit_effector(rs, m, acts)
    gen = work / "eref"
    write_effector(em, gen)
    exe = check_effector.build_host(rs.name, gen, work / "eref_build")
    P = ef.pressure_grid(m, n)
    rows = check_effector.run_forward(exe, P, jacobian=rs.outputs.jacobian)
    ref = ef.reference_forward(rs, P)
    rest = ref["tip"][np.argmin(P.sum(axis=1))]
    e = ef.normalized_errors(rows, ref, rest, rs.outputs.jacobian)
    worst = max(e.values())
    if worst > EFF_REF_TOL:
        raise RuntimeError(f"{rs.name}: the double reference build is {worst:.2g} off the mpmath reference "
                           f"(> {EFF_REF_TOL:g}): it cannot check a float build")
    log(f"[{eff.name}] reference build {rs.name} (double newton) checked against mpmath: max {worst:.2g} on "
        f"{len(P):,} pressure triples")
    return gen, worst


@dataclass
class EffectorSample:
    """A random sample of pressure triples through the float end-effector and its double build."""

    scene: str
    n: int
    seed: int
    errors: dict  # x, y, z (by D), J (by max |J_ref|), dl (per MPAM by its max |dl_ref|), inverse (by D)
    D: float
    status_bad: int
    nonfinite: int
    rt_not_ok: int
    ref_error: float
    workers: int = 1
    seconds: float = 0.0


def effector_sample(eff, gen_dir: Path, work: Path, *, n: int = 1_000_000, seed: int = 1,
                    workers: int | None = None, log=print) -> EffectorSample:
    """``n`` random pressure triples (each coordinate p_min, p_max or uniform) through the float pair
    ``gen_dir/<name>.{h,c}`` and a double newton build of the same end-effector; the round trip
    forward(inverse(tip)) at every float tip of the sample."""
    t0 = time.monotonic()
    name = eff.name
    workers = workers or os.cpu_count() or 1
    ref_dir, ref_err = build_effector_reference(eff, work, log)
    rs = effector_reference_scene(eff)
    exe = host.build_sweep(name, gen_dir, rs.name, ref_dir, work / "esweep", defines=("-DHARNESS_EFFECTOR",))
    parts = max(1, min(workers * CHUNKS_PER_WORKER, n // 1000 or 1))
    sizes = [n // parts + (1 if i < n % parts else 0) for i in range(parts)]
    jobs = [("e", ["e", str(seed * 1_000_003 + i), str(k)], k) for i, k in enumerate(sizes) if k]
    log(f"[{name}] sampled sweep: {n:,} random pressure triples on {workers} workers ...")
    out = _run_pool(exe, jobs, workers, log, f"[{name}] sample", n)
    jac = eff.outputs.jacobian
    nout = 15 if jac else 6
    err, ref = np.zeros(nout), np.zeros(nout)
    D = 0.0
    st = nf = rt_bad = 0
    rt = 0.0
    for recs in out:
        for r in recs:
            if r[0] == "status":
                st += int(r[1])
            elif r[0] == "nonfinite":
                nf += int(r[1])
            elif r[0] == "disp":
                D = max(D, _hexf(r[1]))
            elif r[0] == "eerr":
                k = int(r[1])
                err[k] = max(err[k], _hexf(r[2]))
                ref[k] = max(ref[k], _hexf(r[3]))
            elif r[0] == "ert":
                rt_bad += int(r[1])
                rt = max(rt, _hexf(r[2]))
    e = {c: float(err[i] / D) for i, c in enumerate("xyz")}
    if jac:
        e["J"] = float(err[3:12].max() / ref[3:12].max())
    e["dl"] = float(max(err[-3 + j] / ref[-3 + j] for j in range(3) if ref[-3 + j] > 0))
    if eff.outputs.inverse:
        e["inverse"] = float(rt / D)
    res = EffectorSample(name, n, seed, e, D, st, nf, rt_bad, ref_err, workers, time.monotonic() - t0)
    log(f"[{name}] sampled sweep done in {res.seconds:.0f} s: " + ", ".join(f"{k} {v:.2g}" for k, v in e.items()))
    return res


def stated(x: float) -> float:
    """``x`` rounded up to two significant digits, strictly (the header's figure is a bound)."""
    if not x > 0:
        return 0.0
    exp = math.floor(math.log10(x))
    mant = math.ceil(x / 10.0 ** (exp - 1))
    while True:
        v = float(f"{mant / 10:.1f}e{exp}")
        if v >= x:
            return v
        mant += 1


def describe(res: SweepResult) -> str:
    """The header's sentence on how its figures were obtained."""
    return (f"a bound over every float in [p_min, p_max]: the largest over all {res.n:,} of them of the host "
            f"build of this code against a double newton build of the same actuator, itself within "
            f"{res.ref_error:.2g} of the mpmath reference on {res.ref_grid:,} pressures (docs/verify.md), plus "
            f"that, rounded up")


def problems(res: SweepResult, scene: Scene, header: str) -> list[str]:
    """What the sweep found against the contract (docs/verify.md): [] when nothing."""
    out = []
    name, NAME = scene.name, scene.name.upper()
    if res.status_bad:
        out.append(f"the forward returned a status other than OK for {res.status_bad:,} floats inside the range")
    if res.nonfinite:
        out.append(f"{res.nonfinite:,} non-finite outputs")
    if res.stage_mismatch:
        out.append(f"the stage differs from the reference's at {res.stage_mismatch:,} floats")
    for f, (n, worst, at) in res.mono.items():
        if n:
            out.append(f"{f} is not monotone at {n:,} pairs of consecutive floats (worst {worst} ulp, at p = {at!r})")
    if res.rt is not None:
        if res.rt["not_ok"]:
            out.append(f"inverse(forward(p).dl) is not OK for {res.rt['not_ok']:,} floats")
        if not res.rt["max"] <= scene.target.max_error:
            out.append(f"the round trip lands {res.rt['max']:.2g} (normalized) from dl, above max_error "
                       f"{scene.target.max_error:g} (at p = {res.rt['at']!r})")
    if res.inv is not None:
        if res.inv["not_ok"]:
            out.append(f"the inverse is not OK for {res.inv['not_ok']:,} floats in [DL_MIN, DL_MAX]")
        if res.inv["nonfinite"]:
            out.append(f"the inverse gave {res.inv['nonfinite']:,} non-finite pressures")
        if res.inv["viol"]:
            out.append(f"p(dl) is not monotone at {res.inv['viol']:,} pairs of consecutive floats (worst "
                       f"{res.inv['worst']} ulp, at dl = {res.inv['at']!r})")
    dmin, dmax = _macro(header, f"{NAME}_DL_MIN"), _macro(header, f"{NAME}_DL_MAX")
    if res.exhaustive and res.dl_range is not None and dmin is not None and dmax is not None:
        lo, hi = float(np.float32(dmin)), float(np.float32(dmax))
        if (res.dl_range[0], res.dl_range[2]) != (lo, hi):
            out.append(f"DL_MIN, DL_MAX = {lo!r}, {hi!r} are not the forward's extremes {res.dl_range[0]!r}, "
                       f"{res.dl_range[2]!r}")
    return out


__all__ = ["SweepResult", "sweep", "reference_scene", "build_reference", "REF_TOL", "key", "from_key", "stated",
           "describe", "problems", "EffectorSample", "effector_sample", "effector_reference_scene"]
