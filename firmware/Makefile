# Reference firmware for the myohand serial protocol (docs/serial-protocol.md).
#   make avr    build myohand.hex for an ATmega328P at 16 MHz (Debian: apt-get install gcc-avr avr-libc)
#   make flash  upload with avrdude to an Arduino bootloader on $(PORT)
#   make test   build the host harness with gcc and run its self-test
#               (tests/devices/serial/test_firmware.py drives it much further)
MCU ?= atmega328p
F_CPU ?= 16000000UL
PORT ?= /dev/ttyACM0
CC_AVR ?= avr-gcc
CFLAGS_COMMON := -std=c99 -Wall -Wextra -Werror -pedantic
SRC := protocol.c hand_logic.c

.PHONY: avr flash test clean

avr: myohand.hex

myohand.elf: main_avr.c $(SRC) protocol.h hand_logic.h
	$(CC_AVR) $(CFLAGS_COMMON) -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -o $@ main_avr.c $(SRC)

myohand.hex: myohand.elf
	avr-objcopy -O ihex -R .eeprom $< $@

flash: myohand.hex
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -U flash:w:$<:i

build/harness: test/harness.c $(SRC) protocol.h hand_logic.h
	mkdir -p build
	gcc $(CFLAGS_COMMON) -O2 -o $@ test/harness.c $(SRC)

test: build/harness
	./build/harness selftest

clean:
	rm -rf build myohand.elf myohand.hex
