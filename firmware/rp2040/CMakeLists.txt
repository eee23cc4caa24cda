# The RP2040 image, built with the Raspberry Pi Pico SDK (not part of Debian):
#   export PICO_SDK_PATH=/path/to/pico-sdk
#   cmake -S firmware/rp2040 -B build-rp2040 && cmake --build build-rp2040
# then copy build-rp2040/skyfw.uf2 to the Pico in BOOTSEL mode.
cmake_minimum_required(VERSION 3.13)
include($ENV{PICO_SDK_PATH}/external/pico_sdk_import.cmake)
project(skyfw C CXX ASM)
pico_sdk_init()
add_executable(skyfw main.c hal_rp2040.c ../src/skyfw.c)
target_link_libraries(skyfw pico_stdlib hardware_i2c hardware_uart m)
pico_enable_stdio_usb(skyfw 1)
pico_enable_stdio_uart(skyfw 0)
pico_add_extra_outputs(skyfw)
