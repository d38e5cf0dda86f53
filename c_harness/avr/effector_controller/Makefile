# Three-MPAM end-effector controller firmware for the Arduino Mega 2560 (ATmega2560, 16 MHz).
# docs/effector_controller.md describes the firmware, the wiring and the protocol.
#
#   make hex        $(OUT)/effector_controller.hex      Intel HEX for avrdude (the real firmware)
#   make sim        $(OUT)/effector_controller_sim.elf  -DPLANT_SIM: three simulated plants + script
#   make run-sim    build and run effector_controller_sim.elf in simavr
#   make flash      avrdude -p atmega2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:...
#   make size       avr-size of both images
#   make clean
#
# Variables: GEN=<dir> (default ../../../generated), SCENE=<name> (default eff3, a float effector
# scene with inverse = true), OUT=<dir>, CONFIG='-DNAME=value ...' (overrides config.h), PORT.

SCENE    ?= eff3
SCENE_UC ?= $(shell echo '$(SCENE)' | tr '[:lower:]' '[:upper:]')
GEN      ?= ../../../generated
OUT      ?= .
CONFIG   ?=
PORT     ?= /dev/ttyACM0

MCU      ?= atmega2560
F_CPU    ?= 16000000UL
CC       := avr-gcc
OBJCOPY  := avr-objcopy
SIZE     := avr-size
SIMAVR   ?= simavr
AVRDUDE  ?= avrdude

SRC_DIR  := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))

CFLAGS   = -mmcu=$(MCU) -Os -DF_CPU=$(F_CPU) -std=c99 -Wall -Wextra -Wdouble-promotion -Werror \
           -ffunction-sections -fdata-sections -fstack-usage \
           -DSCENE=$(SCENE) -DSCENE_UC=$(SCENE_UC) -I$(SRC_DIR) -I$(GEN) $(CONFIG)
LDFLAGS  = -mmcu=$(MCU) -Wl,--gc-sections
LDLIBS   = -lm

OBJ      := $(OUT)/obj
OBJ_SIM  := $(OUT)/obj-sim
HEX      := $(OUT)/effector_controller.hex
ELF      := $(OUT)/effector_controller.elf
SIM_ELF  := $(OUT)/effector_controller_sim.elf
DEPS     := $(SRC_DIR)/effector_controller.c $(SRC_DIR)/config.h $(SRC_DIR)/../common/serial.h \
            $(GEN)/$(SCENE).h $(SRC_DIR)/Makefile

.PHONY: all hex sim run-sim flash size clean
all: hex sim
hex: $(HEX)
sim: $(SIM_ELF)

$(OBJ) $(OBJ_SIM):
	mkdir -p $@

# Objects depend on the flags too (CONFIG, GEN): rebuild when they change.
$(OBJ)/flags: FORCE | $(OBJ)
	@echo '$(CFLAGS)' | cmp -s - $@ || echo '$(CFLAGS)' > $@
$(OBJ_SIM)/flags: FORCE | $(OBJ_SIM)
	@echo '$(CFLAGS) -DPLANT_SIM' | cmp -s - $@ || echo '$(CFLAGS) -DPLANT_SIM' > $@
FORCE:

$(OBJ)/effector_controller.o: $(DEPS) $(OBJ)/flags
	$(CC) $(CFLAGS) -c $(SRC_DIR)/effector_controller.c -o $@
$(OBJ)/$(SCENE).o: $(GEN)/$(SCENE).c $(GEN)/$(SCENE).h $(OBJ)/flags
	$(CC) $(CFLAGS) -c $(GEN)/$(SCENE).c -o $@
$(OBJ_SIM)/effector_controller.o: $(DEPS) $(OBJ_SIM)/flags
	$(CC) $(CFLAGS) -DPLANT_SIM -c $(SRC_DIR)/effector_controller.c -o $@
$(OBJ_SIM)/$(SCENE).o: $(GEN)/$(SCENE).c $(GEN)/$(SCENE).h $(OBJ_SIM)/flags
	$(CC) $(CFLAGS) -c $(GEN)/$(SCENE).c -o $@

$(ELF): $(OBJ)/effector_controller.o $(OBJ)/$(SCENE).o
	$(CC) $(LDFLAGS) $^ -o $@ $(LDLIBS)
$(SIM_ELF): $(OBJ_SIM)/effector_controller.o $(OBJ_SIM)/$(SCENE).o
	$(CC) $(LDFLAGS) $^ -o $@ $(LDLIBS)

$(HEX): $(ELF)
	$(OBJCOPY) -O ihex -R .eeprom $< $@
	$(SIZE) $<

run-sim: $(SIM_ELF)
	$(SIMAVR) -m $(MCU) -f $(subst UL,,$(F_CPU)) $<

flash: $(HEX)
	$(AVRDUDE) -p atmega2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:$(HEX):i

size: $(ELF) $(SIM_ELF)
	$(SIZE) $^

clean:
	rm -rf $(OBJ) $(OBJ_SIM) $(HEX) $(ELF) $(SIM_ELF)
