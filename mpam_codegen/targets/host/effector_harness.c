/*
 * Host harness for a generated end-effector scene (docs/effector.md).
 *
 * Build (this is what c_harness/host/effector.mk does):
 *
 *   gcc -std=c99 -Wall -Wextra -Wpedantic -Wdouble-promotion -Werror -O2 \
 *       -DSCENE=<name> -DSCENE_UC=<NAME> -include <gen>/<name>.h \
 *       effector_harness.c <gen>/<name>.c -lm -o effector_harness_<name>
 *
 * The scene header is injected with `-include`; everything scene-specific is reached
 * by token pasting: <name>_real, <name>_tip, <name>_forward, <name>_inverse,
 * <NAME>_HAS_JACOBIAN, <NAME>_HAS_INVERSE, <NAME>_P_MIN, <NAME>_P_MAX.
 *
 * Input, one command per line (blank lines and lines starting with '#' ignored):
 *   f <p1> <p2> <p3>   forward  -> f <status> <x> <y> <z> [<J00> <J01> ... <J22>] <dl1> <dl2> <dl3>
 *                                  (the nine J entries row by row, only if <NAME>_HAS_JACOBIAN)
 *   i <x> <y> <z>      inverse  -> i <status> <p1> <p2> <p3>   (i -1 if <NAME>_HAS_INVERSE is 0)
 *   t                  info     -> t <sizeof(real)> <has_jacobian> <has_inverse> <P_MIN> <P_MAX>
 * Numbers are parsed with strtod (decimal, hex floats, nan, inf), then converted to
 * <name>_real; every real is printed with "%.17g" after a cast to double (exact).
 * Before each call the outputs are preset to NaN, so a member the code forgets to
 * write shows up as nan.
 *
 * Exit status: 0 on success, 2 on a malformed line (message on stderr), 1 on I/O error.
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
#define S(suffix) H_CAT(SCENE, suffix)
#define U(suffix) H_CAT(SCENE_UC, suffix)

typedef S(_real) real_t;
typedef S(_tip) tip_t;

enum { H_HAS_JACOBIAN = U(_HAS_JACOBIAN), H_HAS_INVERSE = U(_HAS_INVERSE) };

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
        x[k] = strtod(s, &end);
        if (end == s)
            return -1;
        s = end;
    }
    return *skip_blanks(s) == '\0' ? 0 : -1;
}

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

#define LINE_MAX_LEN 4096

int main(int argc, char **argv)
{
    FILE *in = stdin;
    char line[LINE_MAX_LEN];
    unsigned long lineno = 0;
    int rc = 0;

    if (argc > 2) {
        fprintf(stderr, "usage: %s [FILE|-]\n", argv[0]);
        return 2;
    }
    if (argc == 2 && strcmp(argv[1], "-") != 0) {
        in = fopen(argv[1], "r");
        if (in == NULL) {
            fprintf(stderr, "effector_harness: cannot open %s: %s\n", argv[1], strerror(errno));
            return 2;
        }
    }
    while (fgets(line, (int)sizeof line, in) != NULL) {
        const char *s;
        double v[3];
        ++lineno;
        s = skip_blanks(line);
        if (*s == '\0' || *s == '#')
            continue;
        if ((s[0] == 'f' || s[0] == 'i') && (s[1] == ' ' || s[1] == '\t') && parse_numbers(s + 1, v, 3) == 0) {
            if (s[0] == 'f')
                do_forward(v);
            else
                do_inverse(v);
        } else if (s[0] == 't' && *skip_blanks(s + 1) == '\0') {
            printf("t %u %d %d", (unsigned)sizeof(real_t), (int)H_HAS_JACOBIAN, (int)H_HAS_INVERSE);
            print_real(U(_P_MIN));
            print_real(U(_P_MAX));
            putchar('\n');
        } else {
            fprintf(stderr, "effector_harness: line %lu: malformed command: %s", lineno, line);
            rc = 2;
            break;
        }
    }
    if (rc == 0 && ferror(in)) {
        fprintf(stderr, "effector_harness: read error\n");
        rc = 1;
    }
    if (in != stdin)
        fclose(in);
    if (fflush(stdout) != 0 || ferror(stdout)) {
        fprintf(stderr, "effector_harness: write error\n");
        if (rc == 0)
            rc = 1;
    }
    return rc;
}
