/*
 * Host harness for one generated scene: a single actuator (docs/contract.md) or, compiled
 * with -DHARNESS_EFFECTOR, an end-effector of three (docs/effector.md).
 *
 * Build (what mpam_codegen.targets.host.build_harness runs; flags: targets/host/__init__.py):
 *
 *   gcc -O2 -std=c99 -Wall -Wextra -Wpedantic -Wdouble-promotion -Werror [-DHARNESS_EFFECTOR] \
 *       -DSCENE=<name> -DSCENE_UC=<NAME> -include <gen>/<name>.h \
 *       harness.c <gen>/<name>.c -lm -o harness_<name>
 *
 * The scene header is injected with `-include`; this file never names it.
 * Everything scene-specific is reached by token pasting on SCENE / SCENE_UC:
 * actuator: <name>_real, <name>_state, <name>_forward, <name>_inverse, <NAME>_FIELD_LIST,
 *           <NAME>_NFIELDS, <NAME>_HAS_INVERSE, <NAME>_P_MIN, <NAME>_P_MAX;
 * effector: <name>_real, <name>_tip, <name>_forward, <name>_inverse, <NAME>_HAS_JACOBIAN,
 *           <NAME>_HAS_INVERSE, <NAME>_P_MIN, <NAME>_P_MAX.
 *
 * Usage: harness_<name> [FILE | -]      (no argument or "-": read stdin)
 *
 * Input, one command per line (leading/trailing blanks allowed; blank lines
 * and lines starting with '#' are ignored and produce no output).  Actuator:
 *   f <p>    forward at pressure p      -> f <status> <stage> <field1> <field2> ...
 *   i <dl>   inverse at displacement dl -> i <status> <p_i>
 *                                          (i -1 if <NAME>_HAS_INVERSE is 0)
 *   n        field names                -> n <field1> <field2> ...
 *   t        scene info                 -> t <sizeof(real)> <has_inverse> <P_MIN> <P_MAX>
 * End-effector:
 *   f <p1> <p2> <p3>   forward  -> f <status> <x> <y> <z> [<J00> <J01> ... <J22>] <dl1> <dl2> <dl3>
 *                                  (the nine J entries row by row, only if <NAME>_HAS_JACOBIAN)
 *   i <x> <y> <z>      inverse  -> i <status> <p1> <p2> <p3>   (i -1 if <NAME>_HAS_INVERSE is 0)
 *   t                  info     -> t <sizeof(real)> <has_jacobian> <has_inverse> <P_MIN> <P_MAX>
 * Numbers are parsed with strtod (decimal, hex floats, nan, inf, -inf), then
 * converted to <name>_real (IEEE round-to-nearest for a float scene).
 * Fields are printed in <NAME>_FIELD_LIST order.  Every real is printed with
 * "%.17g" after a cast to double, so the printed text round-trips exactly.
 * Before each call the outputs are preset to NaN (and an actuator's `stage`
 * to 255), so an output the scene forgets to write shows up as nan / 255.
 *
 * Exit status: 0 on success, 2 on a malformed line or bad usage (message on
 * stderr, naming the line number), 1 on an I/O error.
 */
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#if !defined(SCENE) || !defined(SCENE_UC)
#error "compile with -DSCENE=<name> -DSCENE_UC=<NAME> -include <gen>/<name>.h"
#endif

#define H_CAT_(a, b) a##b
#define H_CAT(a, b) H_CAT_(a, b)
#define H_STR_(x) #x
#define H_STR(x) H_STR_(x)

/* S(_forward) -> <name>_forward, U(_FIELD_LIST) -> <NAME>_FIELD_LIST */
#define S(suffix) H_CAT(SCENE, suffix)
#define U(suffix) H_CAT(SCENE_UC, suffix)

typedef S(_real) real_t;

static void print_real(real_t x)
{
    printf(" %.17g", (double)x);
}

static const char *skip_blanks(const char *s)
{
    while (*s == ' ' || *s == '\t' || *s == '\r' || *s == '\n' || *s == '\v' || *s == '\f')
        ++s;
    return s;
}

static int is_blank(char c)
{
    return c == ' ' || c == '\t' || c == '\r' || c == '\n' || c == '\v' || c == '\f';
}

/* Parse exactly n numbers followed only by blanks. Returns 0 on success. */
static int parse_numbers(const char *s, double *x, int n)
{
    int k;
    for (k = 0; k < n; ++k) {
        char *end;
        s = skip_blanks(s);
        if (*s == '\0')
            return -1;
        errno = 0;
        x[k] = strtod(s, &end); /* ERANGE (overflow to +-HUGE_VAL, underflow) is accepted */
        if (end == s)
            return -1;
        s = end;
    }
    return *skip_blanks(s) == '\0' ? 0 : -1;
}

#ifndef HARNESS_EFFECTOR
/* ======================================================================= actuator */
#define H_NIN 1 /* numbers per f / i command */

typedef S(_state) state_t;

/* Referencing the macros in C (not only in #if) turns a missing definition
 * (e.g. a header that was not included) into a compile error. */
enum {
    H_HAS_INVERSE = U(_HAS_INVERSE),
    H_NFIELDS = U(_NFIELDS)
};

/* Compile-time contract checks: <NAME>_NFIELDS equals the X-macro length. */
#define H_COUNT(f) +1
#define MPAM_FIELD H_COUNT
typedef char h_check_nfields[(0 U(_FIELD_LIST)) == U(_NFIELDS) ? 1 : -1];
#undef MPAM_FIELD

/* Every field must be a <name>_real (an incompatible pointer is an error under
 * -Werror); `stage` must exist. Never called. */
#define H_TYPECHECK(f) q = &s->f;
static void h_typecheck(state_t *s)
{
    real_t *q;
#define MPAM_FIELD H_TYPECHECK
    U(_FIELD_LIST)
#undef MPAM_FIELD
    (void)q;
    (void)s->stage;
}

static void do_forward(const double *v)
{
    state_t out;
    int status;
#define H_PRESET(f) out.f = (real_t)NAN;
#define MPAM_FIELD H_PRESET
    U(_FIELD_LIST)
#undef MPAM_FIELD
#undef H_PRESET
    out.stage = (unsigned char)255;
    status = S(_forward)((real_t)v[0], &out);
    printf("f %d %u", status, (unsigned)out.stage);
#define H_PRINT(f) print_real(out.f);
#define MPAM_FIELD H_PRINT
    U(_FIELD_LIST)
#undef MPAM_FIELD
#undef H_PRINT
    putchar('\n');
}

static void do_inverse(const double *v)
{
#if U(_HAS_INVERSE)
    real_t p = (real_t)NAN;
    int status = S(_inverse)((real_t)v[0], &p);
    printf("i %d", status);
    print_real(p);
    putchar('\n');
#else
    (void)v;
    puts("i -1");
#endif
}

/* 'n': the field names. Returns 0 if the line was this command. */
static int do_names(const char *s)
{
    if (s[0] != 'n' || *skip_blanks(s + 1) != '\0')
        return -1;
    fputs("n", stdout);
#define H_NAME(f) fputs(" " #f, stdout);
#define MPAM_FIELD H_NAME
    U(_FIELD_LIST)
#undef MPAM_FIELD
#undef H_NAME
    putchar('\n');
    return 0;
}

static void do_info(void)
{
    printf("t %u %d", (unsigned)sizeof(real_t), (int)H_HAS_INVERSE);
    print_real(U(_P_MIN));
    print_real(U(_P_MAX));
    putchar('\n');
}

#else
/* =================================================================== end-effector */
#define H_NIN 3

typedef S(_tip) tip_t;

enum { H_HAS_JACOBIAN = U(_HAS_JACOBIAN), H_HAS_INVERSE = U(_HAS_INVERSE) };

static void do_forward(const double *v)
{
    real_t p[3];
    tip_t out;
    int k, status;
    for (k = 0; k < 3; ++k)
        p[k] = (real_t)v[k];
    out.x = out.y = out.z = (real_t)NAN;
#if U(_HAS_JACOBIAN)
    {
        int i;
        for (i = 0; i < 3; ++i)
            for (k = 0; k < 3; ++k)
                out.J[i][k] = (real_t)NAN;
    }
#endif
    for (k = 0; k < 3; ++k)
        out.dl[k] = (real_t)NAN;
    status = S(_forward)(p, &out);
    printf("f %d", status);
    print_real(out.x);
    print_real(out.y);
    print_real(out.z);
#if U(_HAS_JACOBIAN)
    {
        int i;
        for (i = 0; i < 3; ++i)
            for (k = 0; k < 3; ++k)
                print_real(out.J[i][k]);
    }
#endif
    for (k = 0; k < 3; ++k)
        print_real(out.dl[k]);
    putchar('\n');
}

static void do_inverse(const double *v)
{
#if U(_HAS_INVERSE)
    real_t t[3], p[3];
    int k, status;
    for (k = 0; k < 3; ++k) {
        t[k] = (real_t)v[k];
        p[k] = (real_t)NAN;
    }
    status = S(_inverse)(t, p);
    printf("i %d", status);
    for (k = 0; k < 3; ++k)
        print_real(p[k]);
    putchar('\n');
#else
    (void)v;
    puts("i -1");
#endif
}

/* No 'n' command for an end-effector. */
static int do_names(const char *s)
{
    (void)s;
    return -1;
}

static void do_info(void)
{
    printf("t %u %d %d", (unsigned)sizeof(real_t), (int)H_HAS_JACOBIAN, (int)H_HAS_INVERSE);
    print_real(U(_P_MIN));
    print_real(U(_P_MAX));
    putchar('\n');
}
#endif

/* ======================================================================= main */
#define LINE_MAX_LEN 4096

int main(int argc, char **argv)
{
    FILE *in = stdin;
    char line[LINE_MAX_LEN];
    unsigned long lineno = 0;
    int rc = 0;

#ifndef HARNESS_EFFECTOR
    (void)h_typecheck;
#endif
    if (argc > 2) {
        fprintf(stderr, "usage: %s [FILE|-]   (scene " H_STR(SCENE) ")\n", argv[0]);
        return 2;
    }
    if (argc == 2 && strcmp(argv[1], "-") != 0) {
        in = fopen(argv[1], "r");
        if (in == NULL) {
            fprintf(stderr, "harness: cannot open %s: %s\n", argv[1], strerror(errno));
            return 2;
        }
    }

    while (fgets(line, (int)sizeof line, in) != NULL) {
        const char *s;
        size_t len = strlen(line);
        double x[H_NIN];
        ++lineno;
        if (len == sizeof line - 1 && line[len - 1] != '\n') {
            int c = getc(in);
            if (c != EOF) {
                ungetc(c, in);
                fprintf(stderr, "harness: line %lu: longer than %d characters\n",
                        lineno, LINE_MAX_LEN - 2);
                rc = 2;
                break;
            }
        }
        s = skip_blanks(line);
        if (*s == '\0' || *s == '#')
            continue;
        if ((s[0] == 'f' || s[0] == 'i') && is_blank(s[1]) && parse_numbers(s + 1, x, H_NIN) == 0) {
            if (s[0] == 'f')
                do_forward(x);
            else
                do_inverse(x);
        } else if (do_names(s) == 0) {
            /* printed */
        } else if (s[0] == 't' && *skip_blanks(s + 1) == '\0') {
            do_info();
        } else {
            fprintf(stderr, "harness: line %lu: malformed command: %s", lineno, line);
            if (line[len - 1] != '\n')
                fputc('\n', stderr);
            rc = 2;
            break;
        }
    }
    if (rc == 0 && ferror(in)) {
        fprintf(stderr, "harness: read error\n");
        rc = 1;
    }
    if (in != stdin)
        fclose(in);
    if (fflush(stdout) != 0 || ferror(stdout)) {
        fprintf(stderr, "harness: write error\n");
        if (rc == 0)
            rc = 1;
    }
    return rc;
}
