/*
 * Contract harness: statuses and finiteness of one generated scene under the user's compiler
 * flags (-O0 ... -ffast-math) and under the sanitizers (docs/verify.md).
 *
 * Build (mpam_codegen.targets.host.build_contract; the flags are the caller's):
 *
 *   gcc <flags> -std=c99 [-DHARNESS_EFFECTOR] -DSCENE=<name> -DSCENE_UC=<NAME> -include <gen>/<name>.h \
 *       contract.c <gen>/<name>.c -lm -o contract_<name>_<tag>
 *
 * Everything is done on bit patterns, so that -ffast-math (which lets the compiler assume
 * there is no NaN or Inf, and flushes subnormals) cannot change what the harness reads or
 * reports: inputs arrive as hexadecimal bit patterns, outputs are tested for finiteness on
 * their bits and printed as bit patterns.
 *
 * Input, one command per line:
 *   actuator      f <bits>            -> f <status> <stage> <finite> <bits of field 1> ...
 *                 i <bits>            -> i <status> <finite> <bits of p_i>   (i -1 without an inverse)
 *   end-effector  f <b1> <b2> <b3>    -> f <status> <finite> <bits of x> <bits of y> <bits of z>
 *                 i <b1> <b2> <b3>    -> i <status> <finite> <bits of p1> <bits of p2> <bits of p3>
 * <finite> is 1 when every output written is finite.  A float scene's bits are 8 hex digits,
 * a double scene's 16.
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#if !defined(SCENE) || !defined(SCENE_UC)
#error "compile with -DSCENE=<name> -DSCENE_UC=<NAME> -include <gen>/<name>.h"
#endif

#define C_CAT_(a, b) a##b
#define C_CAT(a, b) C_CAT_(a, b)
#define S(suffix) C_CAT(SCENE, suffix)
#define U(suffix) C_CAT(SCENE_UC, suffix)

typedef S(_real) real_t;

static real_t from_bits(unsigned long long b)
{
    real_t x;
    if (sizeof(real_t) == 4) {
        uint32_t u = (uint32_t)b;
        memcpy(&x, &u, sizeof x);
    } else {
        uint64_t u = (uint64_t)b;
        memcpy(&x, &u, sizeof x);
    }
    return x;
}

static unsigned long long to_bits(real_t x)
{
    if (sizeof(real_t) == 4) {
        uint32_t u;
        memcpy(&u, &x, sizeof u);
        return u;
    } else {
        uint64_t u;
        memcpy(&u, &x, sizeof u);
        return u;
    }
}

static int finite_bits(real_t x)
{
    unsigned long long b = to_bits(x);
    if (sizeof(real_t) == 4)
        return (b & 0x7f800000ull) != 0x7f800000ull;
    return (b & 0x7ff0000000000000ull) != 0x7ff0000000000000ull;
}

static void put_bits(real_t x)
{
    printf(sizeof(real_t) == 4 ? " %08llx" : " %016llx", to_bits(x));
}

static int parse(const char *s, unsigned long long *v, int n)
{
    int k;
    for (k = 0; k < n; ++k) {
        char *end;
        v[k] = strtoull(s, &end, 16);
        if (end == s)
            return -1;
        s = end;
    }
    return 0;
}

#ifndef HARNESS_EFFECTOR
#define NIN 1
typedef S(_state) state_t;

static void do_forward(const unsigned long long *b)
{
    state_t out;
    int status, finite = 1;
    memset(&out, 0xff, sizeof out); /* NaN bit patterns: a field left unwritten is not finite */
    status = S(_forward)(from_bits(b[0]), &out);
#define C_FIN(f) finite &= finite_bits(out.f);
#define MPAM_FIELD C_FIN
    U(_FIELD_LIST)
#undef MPAM_FIELD
#undef C_FIN
    printf("f %d %u %d", status, (unsigned)out.stage, finite);
#define C_PUT(f) put_bits(out.f);
#define MPAM_FIELD C_PUT
    U(_FIELD_LIST)
#undef MPAM_FIELD
#undef C_PUT
    putchar('\n');
}

static void do_inverse(const unsigned long long *b)
{
#if U(_HAS_INVERSE)
    real_t p;
    int status;
    memset(&p, 0xff, sizeof p);
    status = S(_inverse)(from_bits(b[0]), &p);
    printf("i %d %d", status, finite_bits(p));
    put_bits(p);
    putchar('\n');
#else
    (void)b;
    puts("i -1");
#endif
}
#else
#define NIN 3
typedef S(_tip) tip_t;

static void do_forward(const unsigned long long *b)
{
    real_t p[3];
    tip_t out;
    int k, status, finite;
    for (k = 0; k < 3; ++k)
        p[k] = from_bits(b[k]);
    memset(&out, 0xff, sizeof out);
    status = S(_forward)(p, &out);
    finite = finite_bits(out.x) && finite_bits(out.y) && finite_bits(out.z);
    for (k = 0; k < 3; ++k)
        finite = finite && finite_bits(out.dl[k]);
#if U(_HAS_JACOBIAN)
    {
        int i;
        for (i = 0; i < 3; ++i)
            for (k = 0; k < 3; ++k)
                finite = finite && finite_bits(out.J[i][k]);
    }
#endif
    printf("f %d %d", status, finite);
    put_bits(out.x);
    put_bits(out.y);
    put_bits(out.z);
    putchar('\n');
}

static void do_inverse(const unsigned long long *b)
{
#if U(_HAS_INVERSE)
    real_t t[3], p[3];
    int k, status, finite = 1;
    for (k = 0; k < 3; ++k)
        t[k] = from_bits(b[k]);
    memset(p, 0xff, sizeof p);
    status = S(_inverse)(t, p);
    for (k = 0; k < 3; ++k)
        finite = finite && finite_bits(p[k]);
    printf("i %d %d", status, finite);
    for (k = 0; k < 3; ++k)
        put_bits(p[k]);
    putchar('\n');
#else
    (void)b;
    puts("i -1");
#endif
}
#endif

int main(void)
{
    char line[512];
    while (fgets(line, (int)sizeof line, stdin) != NULL) {
        unsigned long long b[NIN];
        if ((line[0] != 'f' && line[0] != 'i') || parse(line + 1, b, NIN) != 0) {
            fprintf(stderr, "contract: malformed line: %s", line);
            return 2;
        }
        if (line[0] == 'f')
            do_forward(b);
        else
            do_inverse(b);
    }
    return fflush(stdout) == 0 ? 0 : 1;
}
