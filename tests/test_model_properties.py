"""The paper's claims (MODEL.md section 3) and the model's own invariants, as property tests.

No reference here: the Python model alone, on dense grids (forward is cheap).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from mpam_codegen.spec import FIELDS

MAGIC = math.degrees(math.atan(math.sqrt(2.0)))  # 54.7356 deg
#: dense over the range, then far beyond it, to 1e9 Pa
P_WIDE = np.unique(np.concatenate([np.linspace(0, 800e3, 1601), np.geomspace(1e3, 1e9, 1201)]))

VARIANTS = {
    "mpam60": {},
    "alpha_20": dict(alpha_deg=20.0),
    "alpha_50": dict(alpha_deg=50.0),
    "alpha_60": dict(alpha_deg=60.0),
    "alpha_70": dict(alpha_deg=70.0),
    "alpha_85": dict(alpha_deg=85.0),
    "thin_wall": dict(r_i=0.98 * 0.535e-3),
    "thick_wall": dict(r_i=0.02 * 0.535e-3),
    "gap_0": dict(gap=0.0),
    "k1_k2": dict(k1=0.98, k2=0.5e-3),
    "nu_0.3": dict(nu=0.3),
}


@pytest.fixture(scope="module", params=list(VARIANTS), ids=list(VARIANTS))
def variant(request, mpam60, mt):
    m = mt.model_of(mpam60.with_actuator(**VARIANTS[request.param]))
    return request.param, m, m.forward(P_WIDE)


# --------------------------------------------------------------------------- no contraction before contact
def _pre_contact(m, n=2001):
    pc = m.const.P_c
    return np.unique(np.concatenate([np.linspace(0, pc, n), [np.nextafter(pc, -np.inf)]]))[:-1] if pc > 0 else None


@pytest.mark.parametrize("changes", [
    {}, dict(alpha_deg=70.0), dict(r_i=0.02 * 0.535e-3), dict(r_i=0.98 * 0.535e-3), dict(k1=0.98, k2=0.5e-3),
    dict(nu=0.3), dict(nu=0.4999), dict(nu=0.5 - 1e-9), dict(nu=0.5), dict(nu=0.5, alpha_deg=70.0),
], ids=["mpam60", "alpha_70", "thick", "thin", "k1_k2", "nu_0.3", "nu_0.4999", "nu_0.5-1e-9", "nu_0.5", "nu_0.5_alpha_70"])
def test_no_contraction_before_contact(changes, mpam60, mt):
    m = mt.model_of(mpam60.with_actuator(**changes))
    p = _pre_contact(m)
    assert p[-1] < m.const.P_c
    y = m.forward(p)
    assert np.all(y["stage"] == 0)
    assert np.all(y["dl"] >= 0), f"contraction before contact: min dl = {y['dl'].min()!r}"
    assert np.all(y["ddl_dp"] >= 0) and np.all(y["p_o"] == 0)


def test_nu_half_no_axial_strain_before_contact(mpam60, mt):
    """nu = 0.5: eps0 = r_i^2 (1 - 2 nu)/(D E) is exactly 0, so dl = 0 and beta = alpha before contact.
    (Regression: sympy evalf of the cancelling 2 nu - 1 gave eps0 = -1.4e-191, so dl < 0.)"""
    m = mt.model_of(mpam60.with_actuator(nu=0.5))
    y = m.forward(_pre_contact(m))
    assert m.const.eps0 == 0.0
    assert np.all(y["dl"] == 0) and np.all(y["ddl_dp"] == 0) and np.all(y["dbeta_dp"] == 0)
    assert np.all(y["beta"] == y["beta"][0])


# --------------------------------------------------------------------------- locking angle
def test_beta_approaches_lock_monotonically_never_crossing(variant):
    name, m, y = variant
    c = m.const
    alpha = m.act.alpha_deg
    s1 = y["stage"] == 1
    b = y["beta"][s1]
    assert len(b) > 100
    # contraction below the magic angle, elongation above it (beta_lock is within ~4 deg of it)
    assert (c.delta_beta > 0) == (alpha < MAGIC)
    sign = np.sign(c.delta_beta)
    d = np.diff(b) * sign
    assert np.all(d >= 0), f"{name}: beta turns back at p = {P_WIDE[s1][1:][d < 0][:3]}"
    assert np.all((b - c.beta_lock) * sign < 0), f"{name}: beta reaches or crosses the lock"
    assert np.all((b - c.beta_c) * sign >= 0)
    # strictly on its way: it moves over every decade of pressure beyond P_c
    for lo in (1e5, 1e6, 1e7, 1e8):
        if lo > 2 * c.P_c:
            i, j = np.searchsorted(P_WIDE, [lo, 10 * lo])
            assert (y["beta"][j - 1] - y["beta"][i]) * sign > 0
    # at 1e9 Pa beta is close to the lock
    assert abs(y["beta"][-1] - c.beta_lock) < 2e-3 * abs(c.delta_beta)


@pytest.mark.parametrize("nu", [0.3, 0.4, 0.4999, 0.5])
def test_lock_angle(nu, mpam60, mt):
    """cot^2 beta_lock = (r_o^2 + (1 - 2 nu) r_i^2) / (4 (1 - nu) r_o^2); arctan(sqrt 2) at nu = 0.5."""
    m = mt.model_of(mpam60.with_actuator(nu=nu))
    a = m.act
    c2 = (a.r_o**2 + (1 - 2 * nu) * a.r_i**2) / (4 * (1 - nu) * a.r_o**2)
    assert m.const.beta_lock == pytest.approx(math.atan(1 / math.sqrt(c2)), rel=4e-16)
    if nu == 0.5:
        assert abs(m.const.beta_lock - math.atan(math.sqrt(2))) <= 2.3e-16
    if nu == 0.4999:
        assert math.degrees(m.const.beta_lock) == pytest.approx(54.738, abs=5e-4)  # MODEL.md section 5


def _p_within(m, theta):
    """Lowest pressure at which |beta - beta_lock| <= theta (bisection in log p; beta is monotone)."""
    c = m.const
    lo, hi = max(c.P_c, 1.0), 1e13
    assert abs(m.forward([hi])["beta"][0] - c.beta_lock) <= theta
    for _ in range(80):
        mid = math.sqrt(lo * hi)
        if abs(m.forward([mid])["beta"][0] - c.beta_lock) > theta:
            lo = mid
        else:
            hi = mid
    return hi


@pytest.mark.parametrize("theta_deg", [2.0, 1.0, 0.1, 0.01])
def test_lock_reached_at_far_higher_pressure_from_above(theta_deg, mpam60, mt):
    """alpha = 70 deg needs more than twice the pressure of alpha = 35 deg to come within theta of
    the lock (ratio 1.95, 2.12, 2.31, 2.33 for theta = 2, 1, 0.1, 0.01 deg), although 70 deg starts
    closer to the lock (15.3 deg away against 19.7 deg)."""
    m35 = mt.model_of(mpam60.with_actuator(alpha_deg=35.0))
    m70 = mt.model_of(mpam60.with_actuator(alpha_deg=70.0))
    assert abs(math.radians(70) - m70.const.beta_lock) < abs(math.radians(35) - m35.const.beta_lock)
    th = math.radians(theta_deg)
    p35, p70 = _p_within(m35, th), _p_within(m70, th)
    assert p70 > (1.9 if theta_deg >= 2 else 2.0) * p35, (p35, p70)


def test_thicker_tube_approaches_lock_more_slowly(mpam60, mt):
    """Smaller r_i at fixed r_o: beta lower at every pressure once the thinner tube touches the braid
    (and the distance to its own lock larger), up to 1e9 Pa."""
    r_is = [0.45e-3, 0.4e-3, 0.3e-3, 0.25e-3, 0.15e-3, 0.05e-3, 0.02e-3]
    models = [mt.model_of(mpam60.with_actuator(r_i=r)) for r in r_is]
    ys = [m.forward(P_WIDE) for m in models]
    # the contact pressure rises with the thickness
    assert all(a.const.P_c < b.const.P_c for a, b in zip(models, models[1:]))
    for (ma, ya), (mb, yb), ra, rb in zip(zip(models, ys), zip(models[1:], ys[1:]), r_is, r_is[1:]):
        sel = P_WIDE >= 1.01 * ma.const.P_c
        assert np.all(yb["beta"][sel] < ya["beta"][sel]), f"r_i {rb} vs {ra}"
        da, db = ma.const.beta_lock - ya["beta"][sel], mb.const.beta_lock - yb["beta"][sel]
        assert np.all(db > da), f"r_i {rb} vs {ra}"
        # the slope at contact is smaller for the thicker tube
        assert mb.forward([mb.const.P_c])["dbeta_dp"][0] < ma.forward([ma.const.P_c])["dbeta_dp"][0]


# --------------------------------------------------------------------------- nu -> 0.5
def test_nu_half_is_continuous(mpam60, mt):
    p = np.unique(np.concatenate([np.linspace(0, 800e3, 801), [1e6, 1e7, 1e8, 1e9]]))
    m5 = mt.model_of(mpam60.with_actuator(nu=0.5))
    mn = mt.model_of(mpam60.with_actuator(nu=0.5 - 1e-9))
    y5, yn = m5.forward(p), mn.forward(p)
    assert abs(m5.const.P_c - mn.const.P_c) <= 1e-8 * m5.const.P_c
    assert abs(m5.const.beta_lock - mn.const.beta_lock) <= 1e-8
    both = y5["stage"] == yn["stage"]
    assert both.sum() >= len(p) - 1  # at most a point between the two P_c
    for k in FIELDS:
        scale = np.max(np.abs(y5[k]))
        assert np.max(np.abs(y5[k][both] - yn[k][both])) <= 1e-7 * scale, k


def test_nu_half_works(mpam60, mt):
    m = mt.model_of(mpam60.with_actuator(nu=0.5))
    y = m.forward(P_WIDE)
    for k in FIELDS:
        assert np.all(np.isfinite(y[k])), k
    assert 0 < m.const.P_c < 800e3 and np.all(mt.on_branch(m, y["beta"], y["stage"]))
    # incompressible: the tube's volume is kept, eps_z ~ 0 before contact
    assert np.all(np.abs(y["dl"][y["stage"] == 0]) <= 1e-150)


# --------------------------------------------------------------------------- continuity at P_c
def test_outputs_continuous_at_contact(variant):
    name, m, y = variant
    pc = m.const.P_c
    if pc == 0:  # gap = 0: no stage 0, P = 0 is already in contact, at the rest state
        z = m.forward(np.array([0.0, 5e-324]))
        assert list(z["stage"]) == [1, 1] and z["dl"][0] == 0 and z["dr"][0] == 0 and z["p_o"][0] == 0
        assert z["beta"][0] == m.const.beta_c == pytest.approx(math.radians(m.act.alpha_deg), abs=1e-15)
        return
    below, at, above = np.nextafter(pc, -np.inf), pc, np.nextafter(pc, np.inf)
    z = m.forward(np.array([below, at, above]))
    assert list(z["stage"]) == [0, 1, 1]
    for k in ("dl", "beta", "dr", "p_o"):
        scale = max(np.max(np.abs(y[k])), 1e-300)
        jump = max(abs(z[k][1] - z[k][0]), abs(z[k][2] - z[k][0]))
        assert jump <= 1e-12 * scale, f"{name}: {k} jumps by {jump:.3g} at P_c (scale {scale:.3g})"
    # dr = gap exactly at contact (the tube touches the braid)
    assert z["dr"][1] == pytest.approx(m.act.gap, rel=1e-13)
    # a kink, not a jump: stage 1's slope of dl is negative (contraction) or positive (elongation)
    assert z["ddl_dp"][0] > 0 and np.sign(z["ddl_dp"][1]) == -np.sign(m.const.delta_beta)


# --------------------------------------------------------------------------- derivatives
def _fd(m, p, h):
    """Richardson-extrapolated central differences of dl and beta (error O(h^4))."""
    z = m.forward(np.array([p - 2 * h, p - h, p + h, p + 2 * h]))
    assert len(set(z["stage"])) == 1
    return {k: (8 * (z[k][2] - z[k][1]) - (z[k][3] - z[k][0])) / (12 * h) for k in ("dl", "beta")}, int(z["stage"][0])


def test_derivatives_match_finite_differences(variant):
    name, m, y = variant
    pc = m.const.P_c
    pts = [0.25 * pc, 0.5 * pc, 0.8 * pc] if pc > 0 else []
    pts += [pc + x for x in (0.05 * max(pc, 1e4), 0.5 * max(pc, 1e4))] + [2 * pc + 1e4, 3e5, 7e5, 3e6, 3e7]
    stages = set()
    for p in sorted(set(pts)):
        if p <= 0 or abs(p - pc) < 0.02 * max(pc, 1e4):
            continue
        # stage 0 is linear in p up to acos: a wide step; contact: a step ~1e-3 of the distance to P_c
        h = 0.2 * p if p < pc else min(1e-3 * (p - pc), 1e-3 * p)
        h = min(h, 0.4 * abs(p - pc))
        fd, st = _fd(m, p, h)
        stages.add(st)
        z = m.forward([p])
        for k, dk in (("dl", "ddl_dp"), ("beta", "dbeta_dp")):
            scale = np.max(np.abs(y[dk]))
            assert abs(fd[k] - z[dk][0]) <= 1e-6 * abs(z[dk][0]) + 1e-9 * scale, (
                f"{name} p={p:.4g} stage {st}: {dk} = {z[dk][0]!r}, finite differences {fd[k]!r}")
    assert 1 in stages and (pc == 0 or 0 in stages)


# --------------------------------------------------------------------------- inverse
def test_inverse_round_trip_on_contact_range(variant):
    name, m, y = variant
    c = m.const
    sel = (y["stage"] == 1) & (P_WIDE <= 1e8)
    dl = y["dl"][sel]
    p = m.inverse(dl)
    assert np.all(np.isfinite(p)), f"{name}: inverse gives NaN inside the reachable range"
    assert np.all(p >= 0)
    # the lowest pressure: never above the pressure that produced dl
    assert np.all(p <= P_WIDE[sel] * (1 + 1e-9) + 1e-9)
    back = m.forward(p)["dl"]
    scale = np.max(np.abs(y["dl"]))
    assert np.max(np.abs(back - dl)) <= 1e-13 * scale, f"{name}: forward(inverse(dl)) != dl"
    # where dl is reached only in contact, inverse is the contact pressure that produced it
    only = (dl < 0) if c.delta_beta > 0 else (dl > y["dl"][y["stage"] == 0].max(initial=0.0))
    q = P_WIDE[sel][only]
    assert np.max(np.abs(p[only] - q) / q, initial=0.0) <= 1e-9


def test_inverse_unreachable_is_nan(variant):
    name, m, _ = variant
    c, a = m.const, m.act
    # beyond the locking angle (dl there is never reached) and on the wrong side of the rest length
    dl_lock = a.l0 * (a.k1 * math.cos(c.beta_lock) / c.cos_alpha - 1 + a.k2 / a.l0)
    beyond = dl_lock * 1.01 if dl_lock < 0 else dl_lock * 1.01 + 1e-6
    res = m.inverse(np.array([beyond, 0.0]))
    assert math.isnan(res[0]), f"{name}: dl beyond the lock gave p = {res[0]}"
    assert res[1] == 0.0


def test_p_o_never_negative_on_branch(variant):
    name, m, y = variant
    assert np.all(y["p_o"] >= -1e-9 * np.max(y["p_o"])), f"{name}: min p_o = {y['p_o'].min()!r}"
    assert np.all(y["p_o"][y["stage"] == 0] == 0)
    assert np.all(np.diff(y["p_o"][y["stage"] == 1]) >= -1e-9 * np.max(y["p_o"]))
