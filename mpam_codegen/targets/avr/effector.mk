# AVR harness for one generated float end-effector scene (ATmega2560, 16 MHz, simavr).
#
#   make -f effector.mk SCENE=<name> [GEN=<dir>] [OUT=<dir>] [MODEL_OUT=<dir>] [INPUTS=<inputs.h>] [all|model]
#
# Builds
#   $(MODEL_OUT)/$(SCENE)_model.o            the generated .c alone (its size is the model's footprint)
#   $(OUT)/effector_harness_$(SCENE).elf     effector_harness.c + inputs.h + the model, with -lm
# inputs.h is written by mpam_codegen/effector_verify.py.

SCENE    ?= $(error SCENE is required, e.g. make -f effector.mk SCENE=eff3)
SCENE_UC ?= $(shell echo '$(SCENE)' | tr '[:lower:]' '[:upper:]')
GEN      ?= ../../generated
OUT      ?= build
MODEL_OUT ?= $(OUT)
INPUTS   ?= $(OUT)/inputs.h

MCU      ?= atmega2560
F_CPU    ?= 16000000UL
AVR_GCC  ?= avr-gcc

HERE := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))

CFLAGS  = -mmcu=$(MCU) -Os -std=c99 -Wall -Wextra -Wdouble-promotion -Werror -fstack-usage -DF_CPU=$(F_CPU)
LDFLAGS = -mmcu=$(MCU)
LDLIBS  = -lm

MODEL_O   = $(MODEL_OUT)/$(SCENE)_model.o
HARNESS_O = $(OUT)/effector_harness_$(SCENE).o
ELF       = $(OUT)/effector_harness_$(SCENE).elf

.PHONY: all model clean
all: $(ELF)
model: $(MODEL_O)

$(sort $(OUT) $(MODEL_OUT)):
	mkdir -p $@

$(MODEL_O): $(GEN)/$(SCENE).c $(GEN)/$(SCENE).h $(HERE)/effector.mk | $(MODEL_OUT)
	$(AVR_GCC) $(CFLAGS) -I$(GEN) -c $(GEN)/$(SCENE).c -o $@

$(HARNESS_O): $(HERE)/effector_harness.c $(HERE)/harness_common.h $(GEN)/$(SCENE).h $(INPUTS) $(HERE)/effector.mk | $(OUT)
	$(AVR_GCC) $(CFLAGS) -DSCENE=$(SCENE) -DSCENE_UC=$(SCENE_UC) -I$(GEN) \
	    -include $(INPUTS) -c $(HERE)/effector_harness.c -o $@

$(ELF): $(HARNESS_O) $(MODEL_O)
	$(AVR_GCC) $(LDFLAGS) $(HARNESS_O) $(MODEL_O) -o $@ $(LDLIBS)

clean:
	rm -f $(MODEL_O) $(HARNESS_O) $(ELF)
