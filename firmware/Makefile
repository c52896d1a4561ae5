# The reference firmware: `make` builds the ATmega2560 image and prints avr-size;
# `make host-test` runs the portable core's tests on the host against golden/packets.txt;
# `make sim` builds the simavr harness (sim/pam_sim.c) that runs the ELF in an emulated MCU.
# Everything is built under build/ (never committed). The AVR image is built with -O2, not -Os:
# at -Os avr-gcc shifts one bit per loop turn, which tripled the time of the framing.

BUILD ?= build
CORE := core/pam_wire.c core/pam_frame.c core/pam_rig.c
CORE_H := core/pam_wire.h core/pam_frame.h core/pam_rig.h
WARN := -std=c11 -Wall -Wextra -Werror -Wshadow

CC ?= gcc
HOST_CFLAGS ?= -O2 -g $(WARN) -Wconversion -Wno-sign-conversion -fsanitize=address,undefined

AVR_CC ?= avr-gcc
AVR_OBJCOPY ?= avr-objcopy
AVR_SIZE ?= avr-size
MCU ?= atmega2560
F_CPU ?= 16000000UL
AVR_CFLAGS ?= -O2 $(WARN) -mmcu=$(MCU) -DF_CPU=$(F_CPU) -ffunction-sections -fdata-sections

.PHONY: all avr host-test sim clean
all: avr

avr: $(BUILD)/pam_rig.hex
	$(AVR_SIZE) -C --mcu=$(MCU) $(BUILD)/pam_rig.elf

$(BUILD)/pam_rig.elf: board/atmega2560/main.c $(CORE) $(CORE_H) | $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) -Icore -Wl,--gc-sections -o $@ board/atmega2560/main.c $(CORE)

$(BUILD)/pam_rig.hex: $(BUILD)/pam_rig.elf
	$(AVR_OBJCOPY) -O ihex -R .eeprom $< $@

host-test: $(BUILD)/test_core
	$(BUILD)/test_core golden/packets.txt

$(BUILD)/test_core: test/test_core.c $(CORE) $(CORE_H) | $(BUILD)
	$(CC) $(HOST_CFLAGS) -Icore -o $@ test/test_core.c $(CORE) -lm

sim: $(BUILD)/pam_sim

$(BUILD)/pam_sim: sim/pam_sim.c | $(BUILD)
	$(CC) -O2 $(WARN) -D_DEFAULT_SOURCE -I/usr/include/simavr -o $@ sim/pam_sim.c -lsimavr -lutil -lm

$(BUILD):
	mkdir -p $(BUILD)

clean:
	rm -rf $(BUILD)
