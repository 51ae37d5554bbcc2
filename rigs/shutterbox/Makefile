# unlight shutter box firmware (ATmega328P, 16 MHz) and its host build for the tests.
#   make            firmware: shutterbox.elf / shutterbox.hex (needs avr-g++, avr-libc: Debian gcc-avr avr-libc)
#   make host       the protocol core as a host program (g++), used by tests/test_shutterbox_firmware.py
#   make flash PORT=/dev/ttyUSB0    upload with avrdude through the Arduino bootloader
#   make size       flash and RAM use
# Out-of-tree builds: make BUILD=/tmp/sb
MCU      ?= atmega328p
F_CPU    ?= 16000000UL
BAUD     ?= 115200UL
CHANNELS ?= 4
PORT     ?= /dev/ttyUSB0
BUILD    ?= build
AVRCXX   ?= avr-g++
OBJCOPY  ?= avr-objcopy
AVRSIZE  ?= avr-size
CXX      ?= g++

SRC_DIR  := $(dir $(lastword $(MAKEFILE_LIST)))
AVRFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DSB_BAUD=$(BAUD) -DSB_CHANNELS=$(CHANNELS) \
            -Os -std=gnu++11 -Wall -Wextra -Werror -fno-exceptions -fno-rtti -fno-threadsafe-statics \
            -ffunction-sections -fdata-sections -Wl,--gc-sections
HOSTFLAGS := -O2 -std=c++11 -Wall -Wextra -Werror

.PHONY: all host flash size clean
all: $(BUILD)/shutterbox.hex

$(BUILD)/shutterbox.elf: $(SRC_DIR)avr_main.cpp $(SRC_DIR)protocol.cpp $(SRC_DIR)protocol.h
	@mkdir -p $(BUILD)
	$(AVRCXX) $(AVRFLAGS) -o $@ $(SRC_DIR)avr_main.cpp $(SRC_DIR)protocol.cpp

$(BUILD)/shutterbox.hex: $(BUILD)/shutterbox.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@

host: $(BUILD)/shutterbox-host
$(BUILD)/shutterbox-host: $(SRC_DIR)host_main.cpp $(SRC_DIR)protocol.cpp $(SRC_DIR)protocol.h
	@mkdir -p $(BUILD)
	$(CXX) $(HOSTFLAGS) -o $@ $(SRC_DIR)host_main.cpp $(SRC_DIR)protocol.cpp

size: $(BUILD)/shutterbox.elf
	$(AVRSIZE) -C --mcu=$(MCU) $< 2>/dev/null || $(AVRSIZE) $<

flash: $(BUILD)/shutterbox.hex
	avrdude -p $(MCU) -c arduino -P $(PORT) -b 115200 -U flash:w:$<:i

clean:
	rm -rf $(BUILD)
