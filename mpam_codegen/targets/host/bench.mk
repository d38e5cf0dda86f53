# Host timing bench for one generated scene (see bench.c for the I/O format).
#
#   make -f c_harness/host/bench.mk bench SCENE=<name> [GEN=<dir>] [OUT=<dir>]
#
# SCENE  scene name (required): uses $(GEN)/$(SCENE).h and $(GEN)/$(SCENE).c
# GEN    directory of the generated files (default: generated/ of this repository)
# OUT    build directory (default: build/ next to this file)
#
# Builds $(OUT)/bench_$(SCENE) with gcc -O2 (the scene's .c and bench.c alike),
# the same strict warning flags as the test harness (Makefile), and
# -D_POSIX_C_SOURCE=199309L for clock_gettime under -std=c99.  Used by
# mpam_codegen/bench.py (`python -m mpam_codegen bench`).

ifeq ($(origin CC),default)
CC = gcc
endif

BENCH_HERE := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))

SCENE ?=
GEN   ?= $(BENCH_HERE)/../../generated
OUT   ?= $(BENCH_HERE)/build

SCENE_UC := $(shell printf '%s' '$(SCENE)' | tr '[:lower:]' '[:upper:]')

BENCH_SRC    := $(BENCH_HERE)/bench.c
BENCH_STRICT := -std=c99 -Wall -Wextra -Wpedantic -Wdouble-promotion -Werror
BENCH_OPT    ?= -O2
BENCH_LDLIBS ?= -lm
BENCH_EXE    := $(OUT)/bench_$(SCENE)

.PHONY: bench bench-check-scene bench-print-exe bench-clean
.DEFAULT_GOAL := bench

bench: bench-check-scene $(BENCH_EXE)

bench-check-scene:
ifeq ($(strip $(SCENE)),)
	$(error SCENE is not set: make -f bench.mk bench SCENE=<name> [GEN=dir] [OUT=dir])
endif
	@true

$(BENCH_EXE): $(BENCH_SRC) $(GEN)/$(SCENE).h $(GEN)/$(SCENE).c $(BENCH_HERE)/bench.mk
	@mkdir -p $(OUT)
	$(CC) $(BENCH_OPT) $(BENCH_STRICT) -D_POSIX_C_SOURCE=199309L -DSCENE=$(SCENE) -DSCENE_UC=$(SCENE_UC) \
	    -include $(GEN)/$(SCENE).h -o $@ $(BENCH_SRC) $(GEN)/$(SCENE).c $(BENCH_LDLIBS)

bench-print-exe:
	@echo $(BENCH_EXE)

bench-clean:
	rm -f $(OUT)/bench_*
