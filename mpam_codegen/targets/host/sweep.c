/*
 * Exhaustive sweep of one float actuator scene against a double reference build of the same
 * actuator (docs/verify.md).  Both are linked into this one executable: every internal symbol
 * of a generated .c is static, only <name>_forward / <name>_inverse are external.
 *
 * Build (what mpam_codegen.targets.host.build_sweep runs; flags: targets/host/__init__.py):
 *
 *   gcc -O2 -std=c99 <strict> -DSCENE=<name> -DSCENE_UC=<NAME> -DREF=<ref> -DREF_UC=<REF> \
 *       -include <gen>/<name>.h -include <refgen>/<ref>.h \
 *       sweep.c <gen>/<name>.c <refgen>/<ref>.c -lm -o sweep_<name>
 *
 * The reference build has every field (the pipeline emits it so, without an inverse).
 *
 * Usage:
 *   sweep_<name> f <k_lo> <k_hi> <stride> <rt_abs>
 *       Forward over the float pressures with order keys k_lo, k_lo + stride, ... and always
 *       k_hi (see key() below; for non-negative floats the key is the bit pattern).
 *       rt_abs: the round trip's budget in m (a failure is counted above it).  An optional sixth
 *       argument N prints the first N monotonicity violations as "v <field> <p> <prev> <y> <prev ref> <ref>".
 *   sweep_<name> i <k_lo> <k_hi> <stride> <contact>
 *       Inverse over the float displacements with keys k_lo .. k_hi (same conventions); contact is
 *       +1 when the forward's dl rises with p in contact, -1 when it falls (see inv_sweep).
 *   A chunk that is not the first of its range is run with a leading '+' on the mode
 *   ("+f", "+i") and k_lo = the previous chunk's k_hi: its first input then only seeds the
 *   monotonicity check and is not counted, so abutting chunks check every consecutive pair.
 *
 * Output: one record per line, numbers as C99 hex floats (%a, exact) or decimal integers:
 *   n <inputs>
 *   status <count not OK> <first such input>
 *   nonfinite <count of non-finite outputs> <first such input>
 *   stage <count where the stage differs from the reference's> <first such input>
 *   err <field> <max |y - y_ref|> <input at the max> <max |y_ref|>
 *   mono <field> <violations> <worst, in ulp of the field> <input at the worst>
 *   rt <inverse not OK> <over rt_abs> <max |dl' - dl|> <input at the max>
 *   dl <min dl> <input> <max dl> <input>
 *   (inverse mode)  inv <violations> <worst ulp> <input at the worst>
 *   end
 *
 * Monotonicity: for dl and beta (forward) and p(dl) (inverse), the float output of a pair of
 * consecutive inputs may stay or move in the direction of the reference's move; when the
 * reference does not move in double, in the direction of its derivative at the lower input
 * (dl, beta).  Any other move is a violation; its size is counted in ulp of the field.
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#if !defined(SCENE) || !defined(SCENE_UC) || !defined(REF) || !defined(REF_UC)
#error "compile with -DSCENE=<name> -DSCENE_UC=<NAME> -DREF=<ref> -DREF_UC=<REF> and both headers -include'd"
#endif

#define W_CAT_(a, b) a##b
#define W_CAT(a, b) W_CAT_(a, b)
#define S(suffix) W_CAT(SCENE, suffix)
#define U(suffix) W_CAT(SCENE_UC, suffix)
#define R(suffix) W_CAT(REF, suffix)

typedef S(_real) real_t;

typedef char w_check_float[sizeof(real_t) == 4 ? 1 : -1]; /* the sweep is for float scenes */
typedef char w_check_ref[sizeof(R(_real)) == 8 ? 1 : -1];  /* against a double reference */

#ifndef HARNESS_EFFECTOR
typedef S(_state) state_t;
typedef R(_state) rstate_t;

/* Order key of a float: integers in the order of the reals (-0 and +0 share key 0). */
static int64_t key(float x)
{
    uint32_t b;
    memcpy(&b, &x, sizeof b);
    return (b & 0x80000000u) ? -(int64_t)(b & 0x7fffffffu) : (int64_t)b;
}

static float from_key(int64_t k)
{
    uint32_t b = k >= 0 ? (uint32_t)k : ((uint32_t)(-k) | 0x80000000u);
    float x;
    memcpy(&x, &b, sizeof x);
    return x;
}

static int finite_bits(float x)
{
    uint32_t b;
    memcpy(&b, &x, sizeof b);
    return (b & 0x7f800000u) != 0x7f800000u;
}


#define W_COUNT(f) +1
#define MPAM_FIELD W_COUNT
enum { NF = 0 U(_FIELD_LIST) };
#undef MPAM_FIELD

static const char *const names[NF] = {
#define W_NAME(f) #f,
#define MPAM_FIELD W_NAME
    U(_FIELD_LIST)
#undef MPAM_FIELD
#undef W_NAME
};

static void values(const state_t *s, float *v)
{
    int i = 0;
#define W_GET(f) v[i++] = s->f;
#define MPAM_FIELD W_GET
    U(_FIELD_LIST)
#undef MPAM_FIELD
#undef W_GET
    (void)i;
}

static void ref_values(const rstate_t *r, double *v)
{
    int i = 0;
#define W_GET(f) v[i++] = r->f;
#define MPAM_FIELD W_GET
    U(_FIELD_LIST)
#undef MPAM_FIELD
#undef W_GET
    (void)i;
}

static int sgn(double x)
{
    return (x > 0) - (x < 0);
}

static void usage(const char *prog)
{
    fprintf(stderr, "usage: %s f|+f K_LO K_HI STRIDE RT_ABS [N]  |  %s i|+i K_LO K_HI STRIDE CONTACT\n", prog, prog);
    exit(2);
}

/* ----------------------------------------------------------------------------- forward */
static int fwd_sweep(int seeded, int64_t lo, int64_t hi, int64_t stride, double rt_abs, long show)
{
    int mono_idx[2], mono_der[2], nmono = 0, i, have_prev = 0;
    double max_err[NF], max_ref[NF], arg_err[NF];
    long long mono_n[2] = {0, 0}, mono_worst[2] = {0, 0};
    double mono_at[2] = {0, 0};
    long long n = 0, n_status = 0, n_nonfinite = 0, n_stage = 0, rt_status = 0, rt_over = 0;
    double at_status = 0, at_nonfinite = 0, at_stage = 0, rt_max = 0, rt_at = 0;
    float dl_min = 0, dl_max = 0, pv[NF];
    double dl_min_at = 0, dl_max_at = 0, prv[NF], prev_der[2] = {0, 0};
    int dl_idx = -1, have_dl = 0;
    int64_t k;

    for (i = 0; i < NF; ++i) {
        max_err[i] = max_ref[i] = arg_err[i] = 0;
        if (strcmp(names[i], "dl") == 0) {
            dl_idx = i;
            mono_idx[nmono] = i;
            mono_der[nmono++] = 0;
        } else if (strcmp(names[i], "beta") == 0) {
            mono_idx[nmono] = i;
            mono_der[nmono++] = 1;
        }
    }
    (void)rt_abs;
    for (k = lo;; k += stride) {
        state_t s;
        rstate_t r;
        float p, v[NF];
        double pd, rv[NF], der[2];
        int st, first;
        if (k > hi)
            k = hi;
        p = from_key(k);
        pd = (double)p;
        first = seeded && k == lo;
        memset(&s, 0, sizeof s);
        st = S(_forward)(p, &s);
        (void)R(_forward)(pd, &r);
        values(&s, v);
        ref_values(&r, rv);
        der[0] = r.ddl_dp;
        der[1] = r.dbeta_dp;
        if (!first) {
            ++n;
            if (st != U(_OK) && n_status++ == 0)
                at_status = pd;
            if (s.stage != r.stage && n_stage++ == 0)
                at_stage = pd;
            for (i = 0; i < NF; ++i) {
                double e = fabs((double)v[i] - rv[i]);
                if (!finite_bits(v[i])) {
                    if (n_nonfinite++ == 0)
                        at_nonfinite = pd;
                    e = INFINITY;
                }
                if (e > max_err[i]) {
                    max_err[i] = e;
                    arg_err[i] = pd;
                }
                if (fabs(rv[i]) > max_ref[i])
                    max_ref[i] = fabs(rv[i]);
            }
            if (dl_idx >= 0) {
                float d = v[dl_idx];
                if (!have_dl || d < dl_min) {
                    dl_min = d;
                    dl_min_at = pd;
                }
                if (!have_dl || d > dl_max) {
                    dl_max = d;
                    dl_max_at = pd;
                }
                have_dl = 1;
            }
#if U(_HAS_INVERSE)
            if (dl_idx >= 0) {
                real_t q = 0;
                state_t s2;
                double e;
                if (S(_inverse)(v[dl_idx], &q) != U(_OK))
                    ++rt_status;
                memset(&s2, 0, sizeof s2);
                (void)S(_forward)(q, &s2);
                {
                    float v2[NF];
                    values(&s2, v2);
                    e = fabs((double)v2[dl_idx] - (double)v[dl_idx]);
                }
                if (!(e <= rt_abs))
                    ++rt_over;
                if (e > rt_max || e != e) {
                    rt_max = e;
                    rt_at = pd;
                }
            }
#endif
        }
        if (have_prev) {
            int j;
            for (j = 0; j < nmono; ++j) {
                int f = mono_idx[j];
                long long kd = (long long)(key(v[f]) - key(pv[f]));
                int want = sgn(rv[f] - prv[f]);
                if (want == 0)
                    want = sgn(prev_der[mono_der[j]]);
                if (kd != 0 && (kd > 0 ? 1 : -1) != want) {
                    long long a = kd < 0 ? -kd : kd;
                    if (show-- > 0)
                        printf("v %s %a %a %a %a %a\n", names[f], pd, (double)pv[f], (double)v[f], prv[f], rv[f]);
                    ++mono_n[j];
                    if (a > mono_worst[j]) {
                        mono_worst[j] = a;
                        mono_at[j] = pd;
                    }
                }
            }
        }
        for (i = 0; i < NF; ++i) {
            pv[i] = v[i];
            prv[i] = rv[i];
        }
        prev_der[0] = der[0];
        prev_der[1] = der[1];
        have_prev = 1;
        if (k == hi)
            break;
    }
    printf("n %lld\n", n);
    printf("status %lld %a\n", n_status, at_status);
    printf("nonfinite %lld %a\n", n_nonfinite, at_nonfinite);
    printf("stage %lld %a\n", n_stage, at_stage);
    for (i = 0; i < NF; ++i)
        printf("err %s %a %a %a\n", names[i], max_err[i], arg_err[i], max_ref[i]);
    for (i = 0; i < nmono; ++i)
        printf("mono %s %lld %lld %a\n", names[mono_idx[i]], mono_n[i], mono_worst[i], mono_at[i]);
#if U(_HAS_INVERSE)
    if (dl_idx >= 0)
        printf("rt %lld %lld %a %a\n", rt_status, rt_over, rt_max, rt_at);
#endif
    if (have_dl)
        printf("dl %a %a %a %a\n", (double)dl_min, dl_min_at, (double)dl_max, dl_max_at);
    puts("end");
    return 0;
}

/* ----------------------------------------------------------------------------- inverse */
/* contact: +1 when the forward's dl rises with p in contact (alpha above the lock), -1 when it falls.
 * A pair of consecutive displacements whose pressures both lie before contact must not move p
 * down, both in contact must move it (or not) in the contact's direction; a pair across the
 * switch from one branch to the other (the lowest pressure changes branch) is not compared. */
static int inv_sweep(int seeded, int64_t lo, int64_t hi, int64_t stride, int contact)
{
#if U(_HAS_INVERSE)
    long long n = 0, n_status = 0, n_nonfinite = 0, viol = 0, worst = 0;
    double at_status = 0, at_nonfinite = 0, at_worst = 0;
    float prev = 0;
    int have_prev = 0;
    int64_t k, kc = key(U(_P_C));
    for (k = lo;; k += stride) {
        float dl, p = 0;
        int st, first;
        if (k > hi)
            k = hi;
        dl = from_key(k);
        first = seeded && k == lo;
        st = S(_inverse)(dl, &p);
        if (!first) {
            ++n;
            if (st != U(_OK) && n_status++ == 0)
                at_status = (double)dl;
            if (!finite_bits(p) && n_nonfinite++ == 0)
                at_nonfinite = (double)dl;
        }
        if (have_prev) {
            long long kd = (long long)(key(p) - key(prev));
            int c0 = key(prev) >= kc, c1 = key(p) >= kc;
            int want = c0 != c1 ? 0 : (c1 ? contact : 1);
            if (kd != 0 && want != 0 && (kd > 0 ? 1 : -1) != want) {
                long long a = kd < 0 ? -kd : kd;
                ++viol;
                if (a > worst) {
                    worst = a;
                    at_worst = (double)dl;
                }
            }
        }
        prev = p;
        have_prev = 1;
        if (k == hi)
            break;
    }
    printf("n %lld\n", n);
    printf("status %lld %a\n", n_status, at_status);
    printf("nonfinite %lld %a\n", n_nonfinite, at_nonfinite);
    printf("inv %lld %lld %a\n", viol, worst, at_worst);
    puts("end");
    return 0;
#else
    (void)seeded;
    (void)lo;
    (void)hi;
    (void)stride;
    (void)contact;
    puts("n 0");
    puts("end");
    return 0;
#endif
}

#else
/* ============================================================================ end-effector */
typedef S(_tip) tip_t;
typedef R(_tip) rtip_t;

/* splitmix64: the sample is the same for a seed on every machine */
static uint64_t rng_state;
static uint64_t rng_next(void)
{
    uint64_t z = (rng_state += 0x9e3779b97f4a7c15ull);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    return z ^ (z >> 31);
}

static float rand_pressure(void)
{
    uint64_t r = rng_next();
    unsigned pick = (unsigned)(r & 15u);
    double u = (double)(r >> 11) * (1.0 / 9007199254740992.0);
    if (pick == 0)
        return U(_P_MIN);
    if (pick == 1)
        return U(_P_MAX);
    return (float)((double)U(_P_MIN) + ((double)U(_P_MAX) - (double)U(_P_MIN)) * u);
}

/* Record layout of the effector's outputs: x y z [J00..J22] dl1 dl2 dl3. */
#if U(_HAS_JACOBIAN)
#define NOUT 15
#else
#define NOUT 6
#endif

static void tip_values(const tip_t *t, double *v)
{
    int k = 0, i;
    v[k++] = (double)t->x;
    v[k++] = (double)t->y;
    v[k++] = (double)t->z;
#if U(_HAS_JACOBIAN)
    for (i = 0; i < 9; ++i)
        v[k++] = (double)t->J[i / 3][i % 3];
#endif
    for (i = 0; i < 3; ++i)
        v[k++] = (double)t->dl[i];
}

static void rtip_values(const rtip_t *t, double *v)
{
    int k = 0, i;
    v[k++] = t->x;
    v[k++] = t->y;
    v[k++] = t->z;
#if U(_HAS_JACOBIAN)
    for (i = 0; i < 9; ++i)
        v[k++] = t->J[i / 3][i % 3];
#endif
    for (i = 0; i < 3; ++i)
        v[k++] = t->dl[i];
}

/* e <seed> <n>: n random pressure triples (each coordinate p_min, p_max or uniform), forward of
 * both builds; and the round trip forward(inverse(t)) of the float build at t = its own tip. */
static int eff_sweep(uint64_t seed, long long n)
{
    double max_err[NOUT], max_ref[NOUT], at[NOUT][3], rest[3], disp = 0, rt_max = 0, rt_at[3] = {0, 0, 0};
    long long i, n_nonfinite = 0, n_status = 0, rt_not_ok = 0;
    int k;
    rtip_t r0;
    {
        double p0[3];
        for (k = 0; k < 3; ++k)
            p0[k] = (double)U(_P_MIN);
        (void)R(_forward)(p0, &r0);
        rest[0] = r0.x;
        rest[1] = r0.y;
        rest[2] = r0.z;
    }
    for (k = 0; k < NOUT; ++k) {
        max_err[k] = max_ref[k] = 0;
        at[k][0] = at[k][1] = at[k][2] = 0;
    }
    rng_state = seed;
    for (i = 0; i < n; ++i) {
        float p[3];
        double pd[3], v[NOUT], rv[NOUT], d;
        tip_t t;
        rtip_t r;
        int st;
        for (k = 0; k < 3; ++k) {
            p[k] = rand_pressure();
            pd[k] = (double)p[k];
        }
        st = S(_forward)(p, &t);
        (void)R(_forward)(pd, &r);
        if (st != U(_OK))
            ++n_status;
        tip_values(&t, v);
        rtip_values(&r, rv);
        for (k = 0; k < NOUT; ++k) {
            double e = fabs(v[k] - rv[k]);
            if (v[k] != v[k] || e > 1e300) {
                ++n_nonfinite;
                e = INFINITY;
            }
            if (e > max_err[k]) {
                max_err[k] = e;
                at[k][0] = pd[0];
                at[k][1] = pd[1];
                at[k][2] = pd[2];
            }
            if (fabs(rv[k]) > max_ref[k])
                max_ref[k] = fabs(rv[k]);
        }
        d = sqrt((rv[0] - rest[0]) * (rv[0] - rest[0]) + (rv[1] - rest[1]) * (rv[1] - rest[1]) +
                 (rv[2] - rest[2]) * (rv[2] - rest[2]));
        if (d > disp)
            disp = d;
#if U(_HAS_INVERSE)
        {
            float tg[3], q[3];
            tip_t t2;
            double e;
            tg[0] = t.x;
            tg[1] = t.y;
            tg[2] = t.z;
            if (S(_inverse)(tg, q) != U(_OK))
                ++rt_not_ok;
            (void)S(_forward)(q, &t2);
            e = sqrt(((double)t2.x - (double)t.x) * ((double)t2.x - (double)t.x) +
                     ((double)t2.y - (double)t.y) * ((double)t2.y - (double)t.y) +
                     ((double)t2.z - (double)t.z) * ((double)t2.z - (double)t.z));
            if (e > rt_max || e != e) {
                rt_max = e;
                rt_at[0] = pd[0];
                rt_at[1] = pd[1];
                rt_at[2] = pd[2];
            }
        }
#endif
    }
    printf("n %lld\n", n);
    printf("status %lld\n", n_status);
    printf("nonfinite %lld\n", n_nonfinite);
    printf("disp %a\n", disp);
    for (k = 0; k < NOUT; ++k)
        printf("eerr %d %a %a %a %a %a\n", k, max_err[k], max_ref[k], at[k][0], at[k][1], at[k][2]);
#if U(_HAS_INVERSE)
    printf("ert %lld %a %a %a %a\n", rt_not_ok, rt_max, rt_at[0], rt_at[1], rt_at[2]);
#endif
    puts("end");
    return 0;
}
#endif

int main(int argc, char **argv)
{
    const char *mode;
    int seeded;
    int64_t lo, hi, stride;
#ifdef HARNESS_EFFECTOR
    if (argc == 4 && strcmp(argv[1], "e") == 0)
        return eff_sweep(strtoull(argv[2], NULL, 10), strtoll(argv[3], NULL, 10));
    fprintf(stderr, "usage: %s e SEED N\n", argv[0]);
    (void)mode;
    (void)seeded;
    (void)lo;
    (void)hi;
    (void)stride;
    return 2;
#else
    if (argc < 5)
        usage(argv[0]);
    mode = argv[1];
    seeded = mode[0] == '+';
    if (seeded)
        ++mode;
    lo = strtoll(argv[2], NULL, 10);
    hi = strtoll(argv[3], NULL, 10);
    stride = strtoll(argv[4], NULL, 10);
    if (stride < 1 || hi < lo)
        usage(argv[0]);
    if (strcmp(mode, "f") == 0 && (argc == 6 || argc == 7))
        return fwd_sweep(seeded, lo, hi, stride, strtod(argv[5], NULL), argc == 7 ? strtol(argv[6], NULL, 10) : 0);
    if (strcmp(mode, "i") == 0 && argc == 6)
        return inv_sweep(seeded, lo, hi, stride, (int)strtol(argv[5], NULL, 10));
    usage(argv[0]);
    return 2;
#endif
}
