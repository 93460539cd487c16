# ATmega328P firmware for the MAC serial PWM bridge (docs/protocol.md).
#   make          build/mac_bridge.hex for the Arduino Uno / Nano (avr-gcc, avr-libc)
#   make host     build/host/libmacfirmware.so: the same protocol and controller for host tests
#   make host-decode   build/host/mac_decode: stdin -> decoded frames, with ASan and UBSan
#   make simavr   build/host/mac_simavr: runs the .elf in simavr (Debian: simavr libsimavr-dev)
#   make flash PORT=/dev/ttyACM0   upload with avrdude through the Arduino bootloader
#   make BUILD=/some/dir host      put the outputs elsewhere
BUILD ?= build
MCU ?= atmega328p
F_CPU ?= 16000000UL
PORT ?= /dev/ttyACM0
PROGRAMMER_BAUD ?= 115200

WARNINGS = -Wall -Wextra -Werror -Wshadow -Wstrict-prototypes -Wmissing-prototypes -Wconversion
COMMON_SOURCES = protocol.c controller.c
HEADERS = protocol.h controller.h

AVR_CC ?= avr-gcc
AVR_OBJCOPY ?= avr-objcopy
AVR_SIZE ?= avr-size
AVR_CFLAGS = -std=gnu99 -Os -mmcu=$(MCU) -DF_CPU=$(F_CPU) $(WARNINGS) -ffunction-sections \
             -fdata-sections
AVR_LDFLAGS = -mmcu=$(MCU) -Wl,--gc-sections

HOST_CC ?= gcc
HOST_CFLAGS = -std=c99 -O2 -fPIC $(WARNINGS)

.PHONY: all host host-decode simavr flash clean

all: $(BUILD)/mac_bridge.hex

$(BUILD)/mac_bridge.elf: $(COMMON_SOURCES) main.c $(HEADERS)
	@mkdir -p $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) $(COMMON_SOURCES) main.c $(AVR_LDFLAGS) -o $@
	$(AVR_SIZE) $@

$(BUILD)/mac_bridge.hex: $(BUILD)/mac_bridge.elf
	$(AVR_OBJCOPY) -O ihex -R .eeprom $< $@

host: $(BUILD)/host/libmacfirmware.so

$(BUILD)/host/libmacfirmware.so: $(COMMON_SOURCES) host_api.c $(HEADERS)
	@mkdir -p $(BUILD)/host
	$(HOST_CC) $(HOST_CFLAGS) -Wno-missing-prototypes -shared $(COMMON_SOURCES) host_api.c -o $@

host-decode: $(BUILD)/host/mac_decode

SANITIZE ?= -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer

$(BUILD)/host/mac_decode: $(COMMON_SOURCES) host_decode.c $(HEADERS)
	@mkdir -p $(BUILD)/host
	$(HOST_CC) -std=c99 -O1 -g $(WARNINGS) $(SANITIZE) $(COMMON_SOURCES) host_decode.c -o $@

simavr: $(BUILD)/host/mac_simavr $(BUILD)/mac_bridge.elf

SIMAVR_INCLUDE ?= /usr/include/simavr

$(BUILD)/host/mac_simavr: simavr_run.c
	@mkdir -p $(BUILD)/host
	$(HOST_CC) -std=gnu99 -O2 $(WARNINGS) -isystem $(SIMAVR_INCLUDE) simavr_run.c -lsimavr -o $@

flash: $(BUILD)/mac_bridge.hex
	avrdude -p $(MCU) -c arduino -P $(PORT) -b $(PROGRAMMER_BAUD) -U flash:w:$<:i

clean:
	rm -rf $(BUILD)
