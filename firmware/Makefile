# Reference firmware for the myohand serial protocol (docs/serial-protocol.md).
#   make avr    build myohand.hex for an ATmega328P at 16 MHz (Debian: apt-get install gcc-avr avr-libc)
#   make flash  upload with avrdude to an Arduino bootloader on $(PORT)
#   make test   build the host harness with gcc and run its self-test
#               (tests/devices/serial/test_firmware.py drives it much further)
#   make size   build myohand.elf, print its flash and RAM use, fail above the budget below
#   make sim    build the simulated board's shim (sim/build/libmyohandboard.so, gcc + libsimavr)
MCU ?= atmega328p
F_CPU ?= 16000000UL
PORT ?= /dev/ttyACM0
CC_AVR ?= avr-gcc
CFLAGS_COMMON := -std=c99 -Wall -Wextra -Werror -pedantic
SRC := protocol.c hand_logic.c onboard.c
# -fno-ipa-icf: at -Os gcc folds identical functions, and two identical ISRs (INT0 and INT1
# both run encoder_update) became INT0 *calling* INT1's handler, whose RETI re-enables
# interrupts inside INT0: at a fast encoder edge rate the ISRs nest until the stack overruns
# RAM (found on the simulated board; tests/firmware/test_firmware_build.py checks that no
# handler calls another).
CFLAGS_AVR := -Os -fno-ipa-icf

# Size budget on the ATmega328P: 32 KiB flash, 2 KiB RAM (the rest of RAM is the stack).
FLASH_BYTES := 32768
RAM_BYTES := 2048
BUDGET_PERCENT ?= 75
SIM_CFLAGS := -std=gnu99 -Wall -Wextra -Werror -O2 -fPIC -shared
SIM_LIBS := -lsimavr -lelf

.PHONY: avr flash test size sim clean

avr: myohand.hex

myohand.elf: main_avr.c $(SRC) $(wildcard *.h) Makefile
	$(CC_AVR) $(CFLAGS_COMMON) $(CFLAGS_AVR) -mmcu=$(MCU) -DF_CPU=$(F_CPU) -o $@ main_avr.c $(SRC)

myohand.hex: myohand.elf
	avr-objcopy -O ihex -R .eeprom $< $@

# flash = .text + .data (the initialised data is stored in flash too); RAM = .data + .bss.
size: myohand.elf
	@avr-size $< | awk -v fl=$(FLASH_BYTES) -v ram=$(RAM_BYTES) -v pct=$(BUDGET_PERCENT) \
	  'NR == 2 { f = $$1 + $$2; r = $$2 + $$3; \
	    printf "myohand.elf: flash %d B (%.1f %% of %d), RAM %d B (%.1f %% of %d), budget %d %%\n", \
	      f, 100 * f / fl, fl, r, 100 * r / ram, ram, pct; \
	    if (100 * f > pct * fl || 100 * r > pct * ram) { print "myohand.elf: over the size budget"; exit 1 } }'

sim/build/libmyohandboard.so: sim/board.c
	mkdir -p sim/build
	gcc $(SIM_CFLAGS) -o $@ $< $(SIM_LIBS)

sim: sim/build/libmyohandboard.so

flash: myohand.hex
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -U flash:w:$<:i

build/harness: test/harness.c $(SRC) protocol.h hand_logic.h
	mkdir -p build
	gcc $(CFLAGS_COMMON) -O2 -o $@ test/harness.c $(SRC) -lm

test: build/harness
	./build/harness selftest

clean:
	rm -rf build sim/build myohand.elf myohand.hex
