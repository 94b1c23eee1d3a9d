# convoy-runtime firmware for the Arduino Uno (ATmega328P @ 16 MHz), Debian's gcc-avr/avr-libc.
#
#   make            build build/convoy_firmware.hex, print flash/RAM use, fail over budget
#   make test       compile link.c with the host gcc and check it against the golden vectors
#   make flash      upload with avrdude (PORT=/dev/ttyACM0)
#   make sim        optional: boot the .hex in simavr and check it sends HELLO on the UART
#   make bridge     the simulator's board bridge (host gcc + libsimavr): runs the ELF as a
#                   simulated robot's Uno in `convoy world` ([world] board = "firmware")
#   make test-elf   build/test/convoy_firmware.elf: the firmware with its test hooks
#                   (-DCONVOY_TEST_HOOKS: a frame that hangs the main loop, for the watchdog test)
#   make clean

MCU      ?= atmega328p
F_CPU    ?= 16000000UL
PORT     ?= /dev/ttyACM0
PYTHON   ?= python3
HOST_CC  ?= cc
BUILD    := build
GOLDEN   := ../../protocols/golden/arduino_frames.json

# Budgets of the task: 75 % of the 32 KiB flash (the 512 B Optiboot leaves 32256 B), 60 % of
# the 2 KiB SRAM (static data only; the stack uses the rest).
FLASH_TOTAL := 32768
RAM_TOTAL   := 2048
FLASH_MAX_PERCENT := 75
RAM_MAX_PERCENT   := 60

CC      := avr-gcc
OBJCOPY := avr-objcopy
SIZE    := avr-size
CFLAGS  := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu11 -Wall -Wextra -Werror \
           -ffunction-sections -fdata-sections
LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections

SOURCES := main.c link.c
OBJECTS := $(SOURCES:%.c=$(BUILD)/%.o)

.PHONY: all size test flash sim bridge test-elf clean

all: $(BUILD)/convoy_firmware.hex size

$(BUILD):
	mkdir -p $@

$(BUILD)/%.o: %.c link.h | $(BUILD)
	$(CC) $(CFLAGS) -c $< -o $@

$(BUILD)/convoy_firmware.elf: $(OBJECTS)
	$(CC) $(LDFLAGS) $^ -o $@

$(BUILD)/convoy_firmware.hex: $(BUILD)/convoy_firmware.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(BUILD)/convoy_firmware.elf
	@$(SIZE) -A $< | awk -v ft=$(FLASH_TOTAL) -v rt=$(RAM_TOTAL) \
	  -v fmax=$(FLASH_MAX_PERCENT) -v rmax=$(RAM_MAX_PERCENT) ' \
	  $$1 == ".text" || $$1 == ".data" { flash += $$2 } \
	  $$1 == ".data" || $$1 == ".bss" || $$1 == ".noinit" { ram += $$2 } \
	  END { \
	    fp = 100.0 * flash / ft; rp = 100.0 * ram / rt; \
	    printf "flash: %d of %d bytes (%.1f %%, limit %d %%; 32256 usable beside Optiboot)\n", flash, ft, fp, fmax; \
	    printf "ram:   %d of %d bytes (%.1f %%, limit %d %%; static data, stack not counted)\n", ram, rt, rp, rmax; \
	    if (fp > fmax) { print "FAIL: flash over budget"; exit 1 } \
	    if (rp > rmax) { print "FAIL: ram over budget"; exit 1 } \
	  }'

$(BUILD)/host:
	mkdir -p $@

$(BUILD)/test:
	mkdir -p $@

$(BUILD)/test/%.o: %.c link.h | $(BUILD)/test
	$(CC) $(CFLAGS) -DCONVOY_TEST_HOOKS -c $< -o $@

$(BUILD)/test/convoy_firmware.elf: $(SOURCES:%.c=$(BUILD)/test/%.o)
	$(CC) $(LDFLAGS) $^ -o $@

test-elf: $(BUILD)/test/convoy_firmware.elf

# The bridge links Debian's libsimavr (package libsimavr-dev).
$(BUILD)/host/board_bridge: bridge/board_bridge.c | $(BUILD)/host
	$(HOST_CC) -std=gnu11 -O2 -Wall -Wextra -Werror $< -o $@ -lsimavr -lm

bridge: $(BUILD)/host/board_bridge $(BUILD)/convoy_firmware.elf

$(BUILD)/host/golden_vectors.h: $(GOLDEN) gen_golden.py | $(BUILD)/host
	$(PYTHON) gen_golden.py $(GOLDEN) > $@.tmp && mv $@.tmp $@

$(BUILD)/host/test_link: test_link.c link.c link.h $(BUILD)/host/golden_vectors.h
	$(HOST_CC) -std=c99 -Wall -Wextra -Werror -I$(BUILD)/host -I. test_link.c link.c -o $@

test: $(BUILD)/host/test_link
	$(BUILD)/host/test_link

flash: $(BUILD)/convoy_firmware.hex
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -D -U flash:w:$<:i

sim: $(BUILD)/convoy_firmware.elf
	$(PYTHON) sim_smoke.py $<

clean:
	rm -rf $(BUILD)
