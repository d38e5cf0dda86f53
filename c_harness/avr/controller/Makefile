# MPAM controller firmware for the Arduino Mega 2560 (ATmega2560, 16 MHz).
# docs/controller.md describes the firmware, the wiring and the protocol.
#
#   make hex        $(OUT)/controller.hex      Intel HEX for avrdude (the real firmware)
#   make sim        $(OUT)/controller_sim.elf  -DPLANT_SIM: simulated plant + script
#   make run-sim    build and run controller_sim.elf in simavr
#   make flash      avrdude -p atmega2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:...
#   make size       avr-size of both images
#   make faultbench $(OUT)/faultbench_driver: the host-side fault-injection bench (libsimavr),
#                   which runs $(OUT)/controller.elf (faultbench/faultbench.c describes it)
#   make clean
#
# Variables:
#   GEN=<dir>       generated model (default ../../../generated: the committed one)
#   SCENE=<name>    scene in $(GEN) (default mpam60; SCENE_UC = its upper case)
#   OUT=<dir>       where controller.hex / controller*.elf go (default: this directory);
#                   objects go to $(OUT)/obj and $(OUT)/obj-sim
#   CONFIG='-DNAME=value ...'   override constants of config.h
#   PORT=/dev/ttyACM0           serial port for make flash
#   HOSTCC=gcc, SIMAVR_CFLAGS, SIMAVR_LIBS   the bench's compiler and libsimavr (Debian:
#                   libsimavr-dev; its simavr.pc needs libelf.pc, which only libelf-dev
#                   ships, so without it the default below is used: the shared library
#                   links libelf itself)

SCENE    ?= mpam60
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
HEX      := $(OUT)/controller.hex
ELF      := $(OUT)/controller.elf
SIM_ELF  := $(OUT)/controller_sim.elf
DEPS     := $(SRC_DIR)/controller.c $(SRC_DIR)/config.h $(SRC_DIR)/../common/serial.h $(GEN)/$(SCENE).h $(SRC_DIR)/Makefile

HOSTCC   ?= gcc
SIMAVR_CFLAGS ?= $(shell pkg-config --cflags simavr 2>/dev/null || echo -I/usr/include/simavr)
SIMAVR_LIBS   ?= $(shell pkg-config --libs simavr 2>/dev/null || echo -lsimavr)
BENCH    := $(OUT)/faultbench_driver
BENCH_SRC := $(SRC_DIR)/faultbench/faultbench.c

.PHONY: all hex sim run-sim flash size clean faultbench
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

$(OBJ)/controller.o: $(DEPS) $(OBJ)/flags
	$(CC) $(CFLAGS) -c $(SRC_DIR)/controller.c -o $@
$(OBJ)/$(SCENE).o: $(GEN)/$(SCENE).c $(GEN)/$(SCENE).h $(OBJ)/flags
	$(CC) $(CFLAGS) -c $(GEN)/$(SCENE).c -o $@
$(OBJ_SIM)/controller.o: $(DEPS) $(OBJ_SIM)/flags
	$(CC) $(CFLAGS) -DPLANT_SIM -c $(SRC_DIR)/controller.c -o $@
$(OBJ_SIM)/$(SCENE).o: $(GEN)/$(SCENE).c $(GEN)/$(SCENE).h $(OBJ_SIM)/flags
	$(CC) $(CFLAGS) -c $(GEN)/$(SCENE).c -o $@

$(ELF): $(OBJ)/controller.o $(OBJ)/$(SCENE).o
	$(CC) $(LDFLAGS) $^ -o $@ $(LDLIBS)
$(SIM_ELF): $(OBJ_SIM)/controller.o $(OBJ_SIM)/$(SCENE).o
	$(CC) $(LDFLAGS) $^ -o $@ $(LDLIBS)

$(HEX): $(ELF)
	$(OBJCOPY) -O ihex -R .eeprom $< $@
	$(SIZE) $<

faultbench: $(BENCH) $(ELF)
$(BENCH): $(BENCH_SRC) $(SRC_DIR)/Makefile
	@mkdir -p $(OUT)
	$(HOSTCC) -std=gnu99 -O2 -Wall -Wextra -Werror $(SIMAVR_CFLAGS) -o $@ $(BENCH_SRC) $(SIMAVR_LIBS) -lm

run-sim: $(SIM_ELF)
	$(SIMAVR) -m $(MCU) -f $(subst UL,,$(F_CPU)) $<

flash: $(HEX)
	$(AVRDUDE) -p atmega2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:$(HEX):i

size: $(ELF) $(SIM_ELF)
	$(SIZE) $^

clean:
	rm -rf $(OBJ) $(OBJ_SIM) $(HEX) $(ELF) $(SIM_ELF) $(BENCH)
