/*
 * Host timing bench for one generated scene: nanoseconds per <name>_forward call
 * (value + Jacobian, the whole wrapper included).
 *
 * Build (what mpam_codegen.targets.host.build_bench runs):
 *
 *   gcc -std=c99 -Wall -Wextra -Wpedantic -Wdouble-promotion -Werror -O2 \
 *       -D_POSIX_C_SOURCE=199309L -DSCENE=<name> -DSCENE_UC=<NAME> \
 *       -include <gen>/<name>.h bench.c <gen>/<name>.c -lm -o bench_<name>
 *
 * The scene header is injected with `-include` (as for harness.c); everything
 * scene-specific is reached by token pasting on SCENE / SCENE_UC.
 *
 * Usage: bench_<name> [-r R] [-k REPEATS] [-t TARGET_MS] [FILE | -]
 *
 *   Reads N pressures (Pa), one per line (anything strtod accepts: decimal, hex
 *   floats), from FILE or stdin, converts them to <name>_real, then times
 *   REPEATS (default 15) repeats of R passes over all N pressures, one
 *   <name>_forward call per pressure.  R = 0 (the default) calibrates R so
 *   that one repeat takes about TARGET_MS milliseconds (default 10).  One
 *   untimed pass runs first (warm caches and branch predictors).
 *
 *   Every field of every call is summed into an accumulator that is stored
 *   in a volatile sink after each repeat, and the statuses are OR-ed into
 *   another, so no call can be optimised away (the scene's .c is a separate
 *   translation unit anyway).  The per-call sum is formed first and added to
 *   the loop-carried accumulator once, so the bookkeeping adds one dependent
 *   addition per call.
 *
 * Output (stdout, one line):
 *   bench <name> n <N> r <R> repeats <K> median_ns <x> min_ns <y> max_ns <z>
 *         cpu_median_ns <c> cpu_min_ns <d> sink <s> samples <ns_1> ... <ns_K>
 *         cpu_samples <cpu_1> ... <cpu_K>
 * where ns_i is the wall time of repeat i (CLOCK_MONOTONIC) divided by N * R;
 * median/min/max are over the K repeats.  cpu_* are the same for the process
 * CPU time (CLOCK_PROCESS_CPUTIME_ID) of each repeat: on a shared machine, a
 * repeat whose wall time is well above its CPU time was descheduled.
 *
 * Exit status: 0 on success, 2 on bad usage or a malformed line (message on
 * stderr), 1 on an I/O or clock error.
 */
#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#if !defined(SCENE) || !defined(SCENE_UC)
#error "compile with -DSCENE=<name> -DSCENE_UC=<NAME> -include <gen>/<name>.h"
#endif

#define B_CAT_(a, b) a##b
#define B_CAT(a, b) B_CAT_(a, b)
#define B_STR_(x) #x
#define B_STR(x) B_STR_(x)
#define S(suffix) B_CAT(SCENE, suffix)
#define U(suffix) B_CAT(SCENE_UC, suffix)

typedef S(_real) real_t;
typedef S(_state) state_t;

#define MAX_REPEATS 1000
#define MAX_INPUTS 10000000L

static volatile double sink;
static volatile int sink_status;

static double clock_ns(clockid_t id)
{
    struct timespec ts;
    if (clock_gettime(id, &ts) != 0) {
        perror("bench: clock_gettime");
        exit(1);
    }
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

static double now_ns(void)
{
    return clock_ns(CLOCK_MONOTONIC);
}

/* CPU time of this process: the time it actually ran (not descheduled) */
static double cpu_ns(void)
{
    return clock_ns(CLOCK_PROCESS_CPUTIME_ID);
}

static double last_cpu_ns; /* CPU time of the last run_passes */

/* R passes over the n inputs; returns the elapsed (wall, CLOCK_MONOTONIC) nanoseconds. */
static double run_passes(const real_t *p, long n, long r)
{
    state_t out;
    double acc = 0.0;
    int st = 0;
    long k, i;
    double t0, t1, c0, c1;
    memset(&out, 0, sizeof out);
    c0 = cpu_ns();
    t0 = now_ns();
    for (k = 0; k < r; ++k) {
        for (i = 0; i < n; ++i) {
            double s = 0.0;
            st |= S(_forward)(p[i], &out);
#define B_ADD(f) s += (double)out.f;
#define MPAM_FIELD B_ADD
            U(_FIELD_LIST)
#undef MPAM_FIELD
#undef B_ADD
            acc += s + (double)out.stage;
        }
    }
    t1 = now_ns();
    c1 = cpu_ns();
    last_cpu_ns = c1 - c0;
    sink = acc;
    sink_status = st;
    return t1 - t0;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static long parse_long(const char *s, const char *what)
{
    char *end;
    long v;
    errno = 0;
    v = strtol(s, &end, 10);
    if (end == s || *end != '\0' || errno != 0 || v < 0) {
        fprintf(stderr, "bench: bad %s %s\n", what, s);
        exit(2);
    }
    return v;
}

static void usage(const char *argv0)
{
    fprintf(stderr, "usage: %s [-r R] [-k REPEATS] [-t TARGET_MS] [FILE|-]   (scene " B_STR(SCENE) ")\n",
            argv0);
    exit(2);
}

int main(int argc, char **argv)
{
    long r = 0, repeats = 15, target_ms = 10;
    const char *path = NULL;
    FILE *in = stdin;
    real_t *p = NULL;
    long n = 0, cap = 0, lineno = 0;
    char line[512];
    double samples[MAX_REPEATS], sorted[MAX_REPEATS], cpu[MAX_REPEATS], cpu_sorted[MAX_REPEATS];
    double median, cpu_median;
    long k;
    int a;

    for (a = 1; a < argc; ++a) {
        if (strcmp(argv[a], "-r") == 0 && a + 1 < argc) {
            r = parse_long(argv[++a], "R");
        } else if (strcmp(argv[a], "-k") == 0 && a + 1 < argc) {
            repeats = parse_long(argv[++a], "REPEATS");
        } else if (strcmp(argv[a], "-t") == 0 && a + 1 < argc) {
            target_ms = parse_long(argv[++a], "TARGET_MS");
        } else if (path == NULL && (argv[a][0] != '-' || strcmp(argv[a], "-") == 0)) {
            path = argv[a];
        } else {
            usage(argv[0]);
        }
    }
    if (repeats < 1 || repeats > MAX_REPEATS || target_ms < 1)
        usage(argv[0]);
    if (path != NULL && strcmp(path, "-") != 0) {
        in = fopen(path, "r");
        if (in == NULL) {
            fprintf(stderr, "bench: cannot open %s: %s\n", path, strerror(errno));
            return 2;
        }
    }
    while (fgets(line, (int)sizeof line, in) != NULL) {
        char *s = line, *end;
        double x;
        ++lineno;
        while (*s == ' ' || *s == '\t')
            ++s;
        if (*s == '\0' || *s == '\n' || *s == '\r' || *s == '#')
            continue;
        x = strtod(s, &end);
        if (end == s) {
            fprintf(stderr, "bench: line %ld: not a number: %s", lineno, line);
            return 2;
        }
        if (n == cap) {
            real_t *q;
            cap = cap ? 2 * cap : 1024;
            if (cap > MAX_INPUTS) {
                fprintf(stderr, "bench: more than %ld inputs\n", MAX_INPUTS);
                return 2;
            }
            q = (real_t *)realloc(p, (size_t)cap * sizeof *p);
            if (q == NULL) {
                fprintf(stderr, "bench: out of memory\n");
                return 1;
            }
            p = q;
        }
        p[n++] = (real_t)x;
    }
    if (ferror(in)) {
        fprintf(stderr, "bench: read error\n");
        return 1;
    }
    if (in != stdin)
        fclose(in);
    if (n == 0) {
        fprintf(stderr, "bench: no input pressures\n");
        return 2;
    }

    (void)run_passes(p, n, 1); /* warm-up, untimed */
    if (r == 0) {
        /* calibrate: double R until a repeat takes at least a quarter of the target */
        double t;
        r = 1;
        for (;;) {
            t = run_passes(p, n, r);
            if (t >= 0.25e6 * (double)target_ms || r >= (1L << 30))
                break;
            r *= 2;
        }
        r = (long)((double)r * 1e6 * (double)target_ms / (t > 1.0 ? t : 1.0));
        if (r < 1)
            r = 1;
    }
    for (k = 0; k < repeats; ++k) {
        samples[k] = run_passes(p, n, r) / ((double)n * (double)r);
        sorted[k] = samples[k];
        cpu[k] = last_cpu_ns / ((double)n * (double)r);
        cpu_sorted[k] = cpu[k];
    }
    qsort(sorted, (size_t)repeats, sizeof sorted[0], cmp_double);
    qsort(cpu_sorted, (size_t)repeats, sizeof cpu_sorted[0], cmp_double);
    median = (repeats % 2) ? sorted[repeats / 2] : 0.5 * (sorted[repeats / 2 - 1] + sorted[repeats / 2]);
    cpu_median = (repeats % 2) ? cpu_sorted[repeats / 2]
                               : 0.5 * (cpu_sorted[repeats / 2 - 1] + cpu_sorted[repeats / 2]);
    printf("bench %s n %ld r %ld repeats %ld median_ns %.6g min_ns %.6g max_ns %.6g "
           "cpu_median_ns %.6g cpu_min_ns %.6g sink %.17g samples",
           B_STR(SCENE), n, r, repeats, median, sorted[0], sorted[repeats - 1], cpu_median, cpu_sorted[0],
           (double)sink);
    for (k = 0; k < repeats; ++k)
        printf(" %.6g", samples[k]);
    fputs(" cpu_samples", stdout);
    for (k = 0; k < repeats; ++k)
        printf(" %.6g", cpu[k]);
    putchar('\n');
    free(p);
    if (fflush(stdout) != 0 || ferror(stdout)) {
        fprintf(stderr, "bench: write error\n");
        return 1;
    }
    return 0;
}
