/*
 * Host harness for one generated q15 scene (docs/q15.md): uint16_t code in, int16_t fields out.
 *
 * Build (what mpam_codegen.targets.host.build_harness_q15 runs; flags: targets/host/__init__.py):
 *
 *   gcc -O2 -std=c99 -Wall -Wextra -Wpedantic -Wdouble-promotion -Werror \
 *       -DSCENE=<name> -DSCENE_UC=<NAME> -include <gen>/<name>.h harness_q15.c <gen>/<name>.c
 *
 * Input, one command per line (blank lines and lines starting with '#' are ignored):
 *   f <code>        forward at one code        -> f <status> <stage> <raw field1> <raw field2> ...
 *   F               forward at every code 0..65535, in order: 65,536 'f' lines
 *   i <dl>          inverse at one raw dl      -> i <status> <code>    (i -1 without an inverse)
 *   I <lo> <hi>     inverse at every raw dl lo..hi (-32768 <= lo <= hi <= 32767): 'i' lines
 *   n               field names                -> n <field1> <field2> ...
 *   t               scene info                 -> t q15 <has_inverse> <code_c>
 * Integers in decimal. Before each call the outputs are preset to INT16_MIN (-32768, which no
 * field takes: the tables stay within +-32767) and stage to 255, so an output the code forgets
 * to write shows up. Exit status: 0 on success, 2 on a malformed line.
 */
#include <stdint.h>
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

typedef S(_state) state_t;

/* a q15 header: the marker macro, int16_t fields (an incompatible pointer is an error) */
typedef char h_is_q15[U(_Q15) == 1 ? 1 : -1];
#define H_TYPECHECK(f) q = &s->f;
static void h_typecheck(state_t *s)
{
    int16_t *q;
#define MPAM_FIELD H_TYPECHECK
    U(_FIELD_LIST)
#undef MPAM_FIELD
    (void)q;
    (void)s->stage;
}

static void do_forward(uint16_t code)
{
    state_t out;
    int status;
#define H_PRESET(f) out.f = INT16_MIN;
#define MPAM_FIELD H_PRESET
    U(_FIELD_LIST)
#undef MPAM_FIELD
#undef H_PRESET
    out.stage = (unsigned char)255;
    status = S(_forward)(code, &out);
    printf("f %d %u", status, (unsigned)out.stage);
#define H_PRINT(f) printf(" %d", (int)out.f);
#define MPAM_FIELD H_PRINT
    U(_FIELD_LIST)
#undef MPAM_FIELD
#undef H_PRINT
    putchar('\n');
}

static void do_inverse(long dl)
{
#if U(_HAS_INVERSE)
    uint16_t code = 0xffffu;
    int status = S(_inverse)((int16_t)dl, &code);
    printf("i %d %u\n", status, (unsigned)code);
#else
    (void)dl;
    puts("i -1");
#endif
}

static int parse_longs(const char *s, long *x, int n)
{
    int k;
    for (k = 0; k < n; ++k) {
        char *end;
        x[k] = strtol(s, &end, 10);
        if (end == s)
            return -1;
        s = end;
    }
    while (*s == ' ' || *s == '\t' || *s == '\r' || *s == '\n')
        ++s;
    return *s == '\0' ? 0 : -1;
}

int main(void)
{
    char line[256];
    long lineno = 0;
    (void)h_typecheck;
    while (fgets(line, sizeof line, stdin)) {
        const char *s = line;
        long v[2];
        ++lineno;
        while (*s == ' ' || *s == '\t')
            ++s;
        if (*s == '\0' || *s == '\n' || *s == '\r' || *s == '#')
            continue;
        if (s[0] == 'f' && parse_longs(s + 1, v, 1) == 0 && v[0] >= 0 && v[0] <= 65535) {
            do_forward((uint16_t)v[0]);
        } else if (s[0] == 'F' && parse_longs(s + 1, v, 0) == 0) {
            long c;
            for (c = 0; c <= 65535; ++c)
                do_forward((uint16_t)c);
        } else if (s[0] == 'i' && parse_longs(s + 1, v, 1) == 0 && v[0] >= -32768 && v[0] <= 32767) {
            do_inverse(v[0]);
        } else if (s[0] == 'I' && parse_longs(s + 1, v, 2) == 0 && v[0] >= -32768 && v[0] <= v[1] && v[1] <= 32767) {
            long d;
            for (d = v[0]; d <= v[1]; ++d)
                do_inverse(d);
        } else if (s[0] == 'n' && parse_longs(s + 1, v, 0) == 0) {
            fputs("n", stdout);
#define H_NAME(f) fputs(" " #f, stdout);
#define MPAM_FIELD H_NAME
            U(_FIELD_LIST)
#undef MPAM_FIELD
#undef H_NAME
            putchar('\n');
        } else if (s[0] == 't' && parse_longs(s + 1, v, 0) == 0) {
            printf("t q15 %d %lu\n", (int)U(_HAS_INVERSE), (unsigned long)U(_CODE_C));
        } else {
            fprintf(stderr, "line %ld: malformed command: %s", lineno, line);
            return 2;
        }
    }
    return ferror(stdin) ? 1 : 0;
}
