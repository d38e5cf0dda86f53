# AVR test harness for one generated float scene (ATmega2560, 16 MHz, run in simavr).
#
#   make SCENE=<name> [SCENE_UC=<NAME>] [GEN=<dir of generated files>] \
#        [OUT=<build dir>] [INPUTS=<path of inputs.h>]
#
# Builds
#   $(MODEL_OUT)/$(SCENE)_model.o the generated .c alone (for sizing the model code;
#                                 MODEL_OUT defaults to OUT)
#   $(OUT)/harness_$(SCENE).o     harness.c + inputs.h
#   $(OUT)/harness_$(SCENE).elf   both linked with -lm
# -fstack-usage writes $(SCENE)_model.su and harness_$(SCENE).su next to the objects.
# inputs.h is normally written by mpam_codegen/verify_avr.py.

SCENE    ?= $(error SCENE is required, e.g. make SCENE=my_scene)
SCENE_UC ?= $(shell echo '$(SCENE)' | tr '[:lower:]' '[:upper:]')
GEN      ?= ../../generated
OUT      ?= build
INPUTS   ?= $(OUT)/inputs.h

# Directory of $(SCENE)_model.o (default $(OUT)); lets several harness builds
# (input chunks) share one model object.
MODEL_OUT ?= $(OUT)

MCU      ?= atmega2560
F_CPU    ?= 16000000UL
AVR_GCC  ?= avr-gcc

HARNESS_DIR := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))

CFLAGS   = -mmcu=$(MCU) -Os -std=c99 -Wall -Wextra -Wdouble-promotion -fstack-usage \
           -DF_CPU=$(F_CPU)
LDFLAGS  = -mmcu=$(MCU)
LDLIBS   = -lm

MODEL_O   = $(MODEL_OUT)/$(SCENE)_model.o
HARNESS_O = $(OUT)/harness_$(SCENE).o
ELF       = $(OUT)/harness_$(SCENE).elf

.PHONY: all model clean
all: $(ELF)
model: $(MODEL_O)

MAKEFILE_PATH := $(HARNESS_DIR)/Makefile

$(sort $(OUT) $(MODEL_OUT)):
	mkdir -p $@

$(MODEL_O): $(GEN)/$(SCENE).c $(GEN)/$(SCENE).h $(MAKEFILE_PATH) | $(MODEL_OUT)
	$(AVR_GCC) $(CFLAGS) -I$(GEN) -c $(GEN)/$(SCENE).c -o $@

$(HARNESS_O): $(HARNESS_DIR)/harness.c $(HARNESS_DIR)/harness_common.h $(GEN)/$(SCENE).h $(INPUTS) $(MAKEFILE_PATH) | $(OUT)
	$(AVR_GCC) $(CFLAGS) -DSCENE=$(SCENE) -DSCENE_UC=$(SCENE_UC) -I$(GEN) \
	    -include $(INPUTS) -c $(HARNESS_DIR)/harness.c -o $@

$(ELF): $(HARNESS_O) $(MODEL_O)
	$(AVR_GCC) $(LDFLAGS) $(HARNESS_O) $(MODEL_O) -o $@ $(LDLIBS)

clean:
	rm -f $(MODEL_O) $(HARNESS_O) $(ELF) $(MODEL_OUT)/$(SCENE)_model.su $(OUT)/harness_$(SCENE).su
