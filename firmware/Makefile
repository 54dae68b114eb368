# FabScan firmware: AVR build, host unit tests, simavr harness.
#   make            firmware (build/fabscan.elf, build/fabscan.hex)
#   make test       build and run the GoogleTest host tests
#   make harness    build the simavr harness (build/fabscan-sim)
#   make flash PORT=/dev/ttyACM0   flash an Arduino Uno with avrdude
#   make size | clean

MCU      ?= atmega328p
F_CPU    ?= 16000000UL
PORT     ?= /dev/ttyACM0
BUILD    ?= build

AVR_CC   ?= avr-gcc
OBJCOPY  ?= avr-objcopy
AVR_SIZE ?= avr-size
AVRDUDE  ?= avrdude
CC       ?= cc
CXX      ?= g++

SRC      := src/main.c src/protocol.c src/motion.c
HDR      := src/protocol.h src/motion.h

AVR_CFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu99 -Wall -Wextra -Werror \
              -ffunction-sections -fdata-sections
AVR_LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections

HOST_CFLAGS := -O1 -g -Wall -Wextra -Werror -Isrc
SIM_LIBS := -lsimavr -lsimavrparts -lelf -lpthread

.PHONY: all firmware test harness flash size clean

all: firmware
firmware: $(BUILD)/fabscan.hex $(BUILD)/fabscan.elf

$(BUILD):
	mkdir -p $@

$(BUILD)/fabscan.elf: $(SRC) $(HDR) Makefile | $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) $(AVR_LDFLAGS) -o $@ $(SRC) -lm

$(BUILD)/fabscan.hex: $(BUILD)/fabscan.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(BUILD)/fabscan.elf
	$(AVR_SIZE) --mcu=$(MCU) -C $<

flash: $(BUILD)/fabscan.hex
	$(AVRDUDE) -p m328p -c arduino -P $(PORT) -b 115200 -D -U flash:w:$<:i

$(BUILD)/protocol_test: test/protocol_test.cpp src/protocol.c src/motion.c $(HDR) | $(BUILD)
	$(CC) $(HOST_CFLAGS) -std=c99 -c -o $(BUILD)/host_protocol.o src/protocol.c
	$(CC) $(HOST_CFLAGS) -std=c99 -c -o $(BUILD)/host_motion.o src/motion.c
	$(CXX) $(HOST_CFLAGS) -std=c++17 -o $@ test/protocol_test.cpp \
	    $(BUILD)/host_protocol.o $(BUILD)/host_motion.o -lgtest -lgtest_main -pthread -lm

test: $(BUILD)/protocol_test
	$(BUILD)/protocol_test

harness: $(BUILD)/fabscan-sim

$(BUILD)/fabscan-sim: sim/fabscan_sim.c | $(BUILD)
	$(CC) -O2 -g -std=gnu99 -Wall -Wextra -I/usr/include/simavr -o $@ $< $(SIM_LIBS)

clean:
	rm -rf $(BUILD)
