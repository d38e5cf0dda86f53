# Host harness for one generated scene (see harness.c for the I/O format).
#
#   make SCENE=<name> [GEN=<dir>] [OUT=<dir>] [SAN=1]
#
# SCENE  scene name (required): uses $(GEN)/$(SCENE).h and $(GEN)/$(SCENE).c
# GEN    directory of the generated files (default ../../generated, relative
#        to this directory when run as `make -C c_harness/host`)
# OUT    build directory (default build)
# SAN    1: AddressSanitizer + UBSan build, executable gets a _san suffix
#
# Builds $(OUT)/harness_$(SCENE) (or $(OUT)/harness_$(SCENE)_san).
# The header is force-included (-include), harness.c never names it.

ifeq ($(origin CC),default)
CC = gcc
endif

SCENE ?=
GEN   ?= ../../generated
OUT   ?= build
SAN   ?= 0

SCENE_UC := $(shell printf '%s' '$(SCENE)' | tr '[:lower:]' '[:upper:]')

HERE   := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))
SRC    := $(HERE)/harness.c

STRICT := -std=c99 -Wall -Wextra -Wpedantic -Wdouble-promotion -Werror
CFLAGS ?= -O2
# The strict flags are always appended, even to a CFLAGS given on the command line.
override CFLAGS += $(STRICT)
LDLIBS ?= -lm

ifeq ($(SAN),1)
SANFLAGS := -fsanitize=address,undefined -fno-sanitize-recover=all -g
SUFFIX   := _san
else
SANFLAGS :=
SUFFIX   :=
endif

EXE := $(OUT)/harness_$(SCENE)$(SUFFIX)

.PHONY: all clean print-exe check-scene
.DEFAULT_GOAL := all

all: check-scene $(EXE)

check-scene:
ifeq ($(strip $(SCENE)),)
	$(error SCENE is not set: make SCENE=<name> [GEN=dir] [OUT=dir] [SAN=1])
endif
	@true

$(EXE): $(SRC) $(GEN)/$(SCENE).h $(GEN)/$(SCENE).c | $(OUT)
	$(CC) $(CFLAGS) $(SANFLAGS) -DSCENE=$(SCENE) -DSCENE_UC=$(SCENE_UC) -include $(GEN)/$(SCENE).h -o $@ $(SRC) $(GEN)/$(SCENE).c $(LDFLAGS) $(LDLIBS)

$(OUT):
	mkdir -p $@

print-exe:
	@echo $(EXE)

clean:
	rm -f $(OUT)/harness_*
