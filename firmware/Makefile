# skyfw: host builds (tests, HIL) with the system's cc; an optional Cortex-M0+ (RP2040) build of
# the portable logic with arm-none-eabi-gcc. The board image itself is built with the Raspberry
# Pi Pico SDK (rp2040/CMakeLists.txt).
CC ?= cc
ARM_CC ?= arm-none-eabi-gcc
BUILD ?= build
CFLAGS_COMMON = -std=c99 -Wall -Wextra -Werror -O2
CORE = src/skyfw.c

.PHONY: host cross clean
host: $(BUILD)/skyfw_host $(BUILD)/skyfw_vectors

$(BUILD)/skyfw_host: $(CORE) host/hal_host.c host/main_host.c src/skyfw.h src/hal.h host/hal_host.h
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS_COMMON) -o $@ $(CORE) host/hal_host.c host/main_host.c -lm

$(BUILD)/skyfw_vectors: $(CORE) host/vectors.c host/vectors_hal.c src/skyfw.h src/hal.h
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS_COMMON) -o $@ $(CORE) host/vectors.c host/vectors_hal.c -lm

# The portable logic for the RP2040's core (Cortex-M0+, no FPU), linked against newlib-nano with
# a stub board, to show it fits and needs nothing the board does not have.
cross: $(BUILD)/skyfw_m0plus.elf
$(BUILD)/skyfw_m0plus.elf: $(CORE) rp2040/link_check.c src/skyfw.h src/hal.h
	@mkdir -p $(BUILD)
	$(ARM_CC) -mcpu=cortex-m0plus -mthumb -std=c99 -Wall -Wextra -Werror -Os \
	  -ffunction-sections -fdata-sections --specs=nano.specs --specs=nosys.specs \
	  -Wl,--gc-sections -o $@ $(CORE) rp2040/link_check.c -lm

clean:
	rm -rf $(BUILD)
