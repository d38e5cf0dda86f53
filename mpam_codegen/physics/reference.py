"""High-precision reference: the contact equations (12)-(13) solved directly in 2-D with mpmath.

Deliberately independent of :mod:`derivation` and :mod:`model`: the
equations are typed again from MODEL.md sections 2-4 (stress form, the axial
law), the unknowns are (beta, P_o) as the paper states them, and the solve is
a plain 2-D Newton at ``dps`` digits (default 34) with analytic partial
derivatives.  The
branch is followed by continuation in pressure from the contact point
(beta_c, P_o = 0) at P_c, in small steps, so the solve can never jump onto the
spurious root beyond the locking angle.  The derivatives come from the
implicit function theorem on the same 2x2 system.
"""
from __future__ import annotations

import hashlib
import os
from concurrent.futures import ProcessPoolExecutor
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Sequence

import mpmath as mp
import numpy as np

FIELDS = ("dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp")
#: Bump when the reference's equations or solve change: it invalidates the disk cache.
REFERENCE_VERSION = 2


class ReferenceError(RuntimeError):
    pass


class _Ref:
    def __init__(self, act, dps: int):
        self.dps = dps
        m = mp.mpf
        self.E, self.nu = m(act.E), m(act.nu)
        self.ri, self.rb, self.gap = m(act.r_i), m(act.r_b), m(act.gap)
        self.ro = self.rb - self.gap
        self.al = mp.radians(m(act.alpha_deg))
        self.l0, self.k1, self.k2 = m(act.l0), m(act.k1), m(act.k2)
        self.law = act.model
        self._dir = None
        self.D = self.ro**2 - self.ri**2
        # stage 0 per unit pressure (P_o = 0): A = B' = P ri^2/D, C = C0 P
        q = self.ri**2 / self.D
        c0 = q if self.law == "force-balance" else self.ro**2 / self.D
        self.eps0 = (c0 - 2 * self.nu * q) / self.E
        self.ur0 = self.ro * ((1 - self.nu) * q + (1 + self.nu) * q - self.nu * c0) / self.E
        self.Pc = self.gap / self.ur0 if self.ur0 > 0 else mp.inf
        if mp.isfinite(self.Pc):
            self.beta_c = mp.acos(mp.cos(self.al) * (1 + self.eps0 * self.Pc - self.k2 / self.l0) / self.k1)
        else:
            self.beta_c = None

    # stress form (MODEL.md section 2) with the axial law (section 3)
    def C(self, P, Po, b):
        if self.law == "force-balance":
            return (P * self.ri**2 - 2 * self.ro**2 * Po * mp.cot(b) ** 2) / self.D
        return P * (3 * mp.cos(b) ** 2 - 1) / mp.sin(self.al) ** 2 + P * self.ro**2 / self.D

    def F(self, P, Po, b):
        A = (P * self.ri**2 - Po * self.ro**2) / self.D
        Bp = (P - Po) * self.ri**2 / self.D
        C = self.C(P, Po, b)
        eps = (C - 2 * self.nu * A) / self.E
        ur = self.ro * ((1 - self.nu) * A + (1 + self.nu) * Bp - self.nu * C) / self.E
        e = self.k1 * mp.cos(b) / mp.cos(self.al) - 1 + self.k2 / self.l0
        g = self.gap + self.rb * (mp.sin(b) / mp.sin(self.beta_c) - 1)
        # rows scaled to strains
        return [eps - e, (ur - g) / self.ro]

    def jac(self, P, Po, b):
        """Analytic partials of F with respect to (beta, P_o, P_i): cols[k][i] = dF_i / d var_k."""
        D, E, nu, ri, ro = self.D, self.E, self.nu, self.ri, self.ro
        if self.law == "force-balance":
            cot = mp.cot(b)
            dC = (4 * ro**2 * Po * cot / mp.sin(b) ** 2 / D, -2 * ro**2 * cot**2 / D, ri**2 / D)
        else:
            s2 = mp.sin(self.al) ** 2
            dC = (-6 * P * mp.cos(b) * mp.sin(b) / s2, mp.mpf(0), (3 * mp.cos(b) ** 2 - 1) / s2 + ro**2 / D)
        dA = (mp.mpf(0), -ro**2 / D, ri**2 / D)
        dB = (mp.mpf(0), -ri**2 / D, ri**2 / D)
        de = (-self.k1 * mp.sin(b) / mp.cos(self.al), mp.mpf(0), mp.mpf(0))
        dg = (self.rb * mp.cos(b) / mp.sin(self.beta_c) / ro, mp.mpf(0), mp.mpf(0))
        return [[(dC[k] - 2 * nu * dA[k]) / E - de[k],
                 ((1 - nu) * dA[k] + (1 + nu) * dB[k] - nu * dC[k]) / E - dg[k]] for k in range(3)]

    def newton(self, P, b, Po):
        # quadratic convergence: once a step is below 10^(-dps/2 + 2), the error after it is
        # about its square, far below the working precision's need
        tol = mp.mpf(10) ** (-(self.dps // 2 - 2))
        for _ in range(60):
            F = self.F(P, Po, b)
            J = self.jac(P, Po, b)
            a11, a12, a21, a22 = J[0][0], J[1][0], J[0][1], J[1][1]
            det = a11 * a22 - a12 * a21
            db = (F[0] * a22 - a12 * F[1]) / det
            dPo = (a11 * F[1] - a21 * F[0]) / det
            b, Po = b - db, Po - dPo
            if abs(db) < tol and abs(dPo) <= tol * (abs(Po) + P + 1):
                b, Po = self._polish(P, b, Po)
                return b, Po
        raise ReferenceError(f"2-D Newton did not converge at P = {mp.nstr(P, 10)}")

    def _polish(self, P, b, Po):
        F = self.F(P, Po, b)
        J = self.jac(P, Po, b)
        a11, a12, a21, a22 = J[0][0], J[1][0], J[0][1], J[1][1]
        det = a11 * a22 - a12 * a21
        return b - (F[0] * a22 - a12 * F[1]) / det, Po - (a11 * F[1] - a21 * F[0]) / det

    def _on_branch(self, b_prev, b_new, Po_new, P) -> bool:
        if self._dir is None:
            db, _ = self.tangent(self.Pc, self.beta_c, mp.mpf(0))
            self._dir = mp.sign(db)
        tol = mp.mpf(10) ** (-(self.dps // 2))
        return (b_new - b_prev) * self._dir >= -tol and Po_new >= -tol * (P + 1) and 0 < b_new < mp.pi / 2

    def tangent(self, P, b, Po):
        """(dbeta/dP, dP_o/dP) on the branch (implicit function theorem)."""
        J = self.jac(P, Po, b)
        a11, a12, a21, a22 = J[0][0], J[1][0], J[0][1], J[1][1]
        f1, f2 = J[2][0], J[2][1]
        det = a11 * a22 - a12 * a21
        return -(f1 * a22 - a12 * f2) / det, -(a11 * f2 - a21 * f1) / det

    def outputs_contact(self, P, b, Po):
        J = self.jac(P, Po, b)
        a11, a12, a21, a22 = J[0][0], J[1][0], J[0][1], J[1][1]
        f1, f2 = J[2][0], J[2][1]
        det = a11 * a22 - a12 * a21
        dbeta = -(f1 * a22 - a12 * f2) / det
        e = self.k1 * mp.cos(b) / mp.cos(self.al) - 1 + self.k2 / self.l0
        de = -self.k1 * mp.sin(b) / mp.cos(self.al)
        g = self.gap + self.rb * (mp.sin(b) / mp.sin(self.beta_c) - 1)
        return {"dl": self.l0 * e, "beta": b, "dr": g, "p_o": Po,
                "ddl_dp": self.l0 * de * dbeta, "dbeta_dp": dbeta, "stage": 1}

    def outputs_stage0(self, P):
        eps = self.eps0 * P
        cb = mp.cos(self.al) * (1 + eps - self.k2 / self.l0) / self.k1
        return {"dl": self.l0 * eps, "beta": mp.acos(cb), "dr": self.ur0 * P, "p_o": mp.mpf(0),
                "ddl_dp": self.l0 * self.eps0,
                "dbeta_dp": -(mp.cos(self.al) / self.k1) * self.eps0 / mp.sqrt(1 - cb**2), "stage": 0}

    def solve(self, pressures: Sequence[float]) -> list[dict]:
        P = [mp.mpf(float(p)) for p in pressures]
        order = sorted(range(len(P)), key=lambda i: P[i])
        res: list[dict | None] = [None] * len(P)
        b, Po, Pprev = self.beta_c, mp.mpf(0), self.Pc
        for i in order:
            p = P[i]
            if not mp.isfinite(self.Pc) or p < self.Pc:
                res[i] = self.outputs_stage0(p)
                continue
            # continuation: at most a factor 1.5 in (P - P_c) per step, halved while a step
            # fails to converge or leaves the branch (beta must keep moving away from beta_c
            # in the branch's direction, P_o must stay >= 0)
            q0, q1 = Pprev - self.Pc, p - self.Pc
            while q1 > q0:
                qn = min(q1, q0 * mp.mpf("1.5") if q0 > 0 else q1 * mp.mpf("1e-6"))
                for _ in range(60):
                    try:
                        db, dPo = self.tangent(self.Pc + q0, b, Po)
                        bn, Pon = self.newton(self.Pc + qn, b + db * (qn - q0), Po + dPo * (qn - q0))
                    except (ReferenceError, ZeroDivisionError):
                        bn = None
                    if bn is not None and self._on_branch(b, bn, Pon, self.Pc + qn):
                        break
                    qn = q0 + (qn - q0) / 2
                else:
                    raise ReferenceError(f"continuation stalled at P = {mp.nstr(self.Pc + q0, 10)}")
                b, Po, q0 = bn, Pon, qn
            Pprev = p
            res[i] = self.outputs_contact(p, b, Po)
        return res  # type: ignore[return-value]


def _solve_chunk(args):
    act, pressures, dps = args
    with mp.workdps(dps):
        rows = _Ref(act, dps).solve(pressures)
        return [[float(r[k]) for k in FIELDS] + [r["stage"]] for r in rows]


def cache_dir() -> Path | None:
    d = os.environ.get("MPAM_CODEGEN_CACHE", str(Path.home() / ".cache" / "mpam_codegen"))
    return None if d in ("", "0", "off") else Path(d)


def _key(act, pressures: tuple, dps: int) -> str:
    h = hashlib.sha256(repr((sorted(vars(act).items()), dps, REFERENCE_VERSION)).encode())
    h.update(np.asarray(pressures, dtype=np.float64).tobytes())
    return h.hexdigest()[:32]


@lru_cache(maxsize=64)
def _cached(act, pressures: tuple, dps: int):
    cache = cache_dir()
    path = cache / f"ref-{_key(act, pressures, dps)}.npz" if cache else None
    if path is not None and path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in (*FIELDS, "stage")}
    n = len(pressures)
    workers = min(os.cpu_count() or 1, 4) if n >= 400 else 1
    if workers > 1:
        # contiguous chunks of the sorted pressures; each continues from the contact point
        order = np.argsort(np.asarray(pressures), kind="stable")
        chunks = np.array_split(order, workers)
        jobs = [(act, tuple(pressures[i] for i in ch), dps) for ch in chunks]
        with ProcessPoolExecutor(workers) as ex:
            parts = list(ex.map(_solve_chunk, jobs))
        rows: list = [None] * n
        for ch, part in zip(chunks, parts):
            for i, r in zip(ch, part):
                rows[i] = r
    else:
        rows = _solve_chunk((act, pressures, dps))
    arr = np.array(rows, dtype=float)
    out = {k: arr[:, j].copy() for j, k in enumerate(FIELDS)}
    out["stage"] = arr[:, len(FIELDS)].astype(np.int8)
    if path is not None:
        save_npz(path, out)
    return out


def save_npz(path: Path, arrays: dict) -> None:
    """Write a cache file atomically (rename into place); an unwritable cache is no reason to fail."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except OSError:
        pass


def forward(act, pressures: Iterable[float], dps: int = 34) -> dict[str, np.ndarray]:
    """Reference outputs (rounded to double) at ``pressures``; keys FIELDS + ``stage``.

    Results are cached in memory and on disk (``~/.cache/mpam_codegen``, or
    ``$MPAM_CODEGEN_CACHE``; ``off`` disables it), keyed by the actuator, the
    pressures, the precision and :data:`REFERENCE_VERSION`.
    """
    out = _cached(act, tuple(float(p) for p in np.atleast_1d(pressures)), dps)
    return {k: v.copy() for k, v in out.items()}


def contact_pressure(act, dps: int = 34) -> float:
    with mp.workdps(dps):
        return float(_Ref(act, dps).Pc)


def normalized_error(y: np.ndarray, y_ref: np.ndarray) -> float:
    """max |y - y_ref| / max |y_ref| (MODEL.md section 9)."""
    y, y_ref = np.asarray(y, float), np.asarray(y_ref, float)
    scale = np.max(np.abs(y_ref))
    err = np.max(np.abs(y - y_ref))
    if scale == 0:
        return float(err)
    return float(err / scale)
