# Host harness for one generated end-effector scene (see effector_harness.c).
#
#   make -f effector.mk SCENE=<name> [GEN=<dir>] [OUT=<dir>] [SAN=1]
#
# Builds $(OUT)/effector_harness_$(SCENE) (or ..._san with AddressSanitizer + UBSan).
# The header is force-included (-include), effector_harness.c never names it.

ifeq ($(origin CC),default)
CC = gcc
endif

SCENE ?=
GEN   ?= ../../generated
OUT   ?= build
SAN   ?= 0

SCENE_UC := $(shell printf '%s' '$(SCENE)' | tr '[:lower:]' '[:upper:]')
HERE     := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))
SRC      := $(HERE)/effector_harness.c

STRICT := -std=c99 -Wall -Wextra -Wpedantic -Wdouble-promotion -Werror
CFLAGS ?= -O2
override CFLAGS += $(STRICT)
LDLIBS ?= -lm

ifeq ($(SAN),1)
SANFLAGS := -fsanitize=address,undefined -fno-sanitize-recover=all -g
SUFFIX   := _san
else
SANFLAGS :=
SUFFIX   :=
endif

EXE := $(OUT)/effector_harness_$(SCENE)$(SUFFIX)

.PHONY: all clean check-scene
.DEFAULT_GOAL := all

all: check-scene $(EXE)

check-scene:
ifeq ($(strip $(SCENE)),)
	$(error SCENE is not set: make -f effector.mk SCENE=<name> [GEN=dir] [OUT=dir] [SAN=1])
endif
	@true

$(EXE): $(SRC) $(GEN)/$(SCENE).h $(GEN)/$(SCENE).c | $(OUT)
	$(CC) $(CFLAGS) $(SANFLAGS) -DSCENE=$(SCENE) -DSCENE_UC=$(SCENE_UC) -include $(GEN)/$(SCENE).h -o $@ $(SRC) $(GEN)/$(SCENE).c $(LDFLAGS) $(LDLIBS)

$(OUT):
	mkdir -p $@

clean:
	rm -f $(OUT)/effector_harness_*
