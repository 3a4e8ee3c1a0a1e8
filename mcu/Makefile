# AINS MCU motor program. Portable core + one board file per target; every build -Wall -Wextra -Werror.
#   make host        gcc -O2                       -> build/host/motor_ctrl
#   make host-asan   gcc ASan/UBSan                 -> build/host-asan/motor_ctrl
#   make stm32f405   arm-none-eabi-gcc (Cortex-M4F) -> build/stm32f405/motor_ctrl.{elf,bin,hex,map}
#   make netduinoplus2  the same core for QEMU's netduinoplus2 (-DBOARD_QEMU, plant port on USART2)
#                    -> build/netduinoplus2/motor_ctrl.{elf,bin,map}, size.txt
#   make hil         a real STM32F405 with that plant port on USART2 (-DBOARD_HIL, the chip's clocks)
#                    -> build/hil/motor_ctrl.{elf,bin,hex,map}, size.txt
#   make lib         core as a shared library for the ctypes tests -> build/lib/libmc_core.so
#   make lib-asan    the same under ASan/UBSan (LD_PRELOAD libasan) -> build/lib-asan/libmc_core.so
#   make tools       frame vector checker + parser bench (plain and ASan) -> build/tools/
#   make fuzz        clang libFuzzer over decoder + command handler -> build/fuzz/fuzz_frames
#   make all         host host-asan stm32f405 netduinoplus2 hil lib lib-asan tools
# Build id: the first 32 bits of SHA-256 over the board name, the image's sources (core + board
# files) and this Makefile, so the same sources give the same id; written as hex to
# build/<board>/build_id.txt and compiled in (HELLO reports it; symbol mc_build_id in the ELF).

CC        ?= gcc
CLANG     ?= clang
CROSS     ?= arm-none-eabi-
WARN      := -Wall -Wextra -Werror -Wshadow -Wstrict-prototypes -Wmissing-prototypes -std=c11
CORE      := motor_ctrl.c protocol.c cobs.c control.c params.c can_map.c
HDRS      := motor_ctrl.h protocol.h cobs.h control.h params.h hal.h can_map.h board/host_slcan.h board/plant.h
B         := build

id_of = $(shell (echo $(2); cat $(1)) | sha256sum | cut -c1-8)

HOST_SRC  := $(CORE) board/host.c board/host_slcan.c
HOST_ID   := $(call id_of,$(HOST_SRC) $(HDRS) Makefile,host)
STM_SRC   := $(CORE) board/stm32f405.c board/stm32f405_startup.c board/stm32f405_can.c
STM_ID    := $(call id_of,$(STM_SRC) $(HDRS) board/stm32f405.ld board/stm32f405_regs.h Makefile,stm32f405)

.PHONY: all host host-asan stm32f405 netduinoplus2 hil lib lib-asan tools fuzz clean check-cross

all: host host-asan stm32f405 netduinoplus2 hil lib lib-asan tools

host: $(B)/host/motor_ctrl $(B)/host/build_id.txt
host-asan: $(B)/host-asan/motor_ctrl $(B)/host-asan/build_id.txt
stm32f405: check-cross $(B)/stm32f405/motor_ctrl.elf $(B)/stm32f405/build_id.txt
netduinoplus2: check-cross $(B)/netduinoplus2/motor_ctrl.elf $(B)/netduinoplus2/build_id.txt
hil: check-cross $(B)/hil/motor_ctrl.elf $(B)/hil/build_id.txt
lib: $(B)/lib/libmc_core.so
lib-asan: $(B)/lib-asan/libmc_core.so
tools: $(B)/tools/frametool $(B)/tools/frametool-asan
fuzz: $(B)/fuzz/fuzz_frames

HOST_CFLAGS := $(WARN) -D_GNU_SOURCE -DBUILD_ID=0x$(HOST_ID)u
ASAN_FLAGS  := -O1 -g -fno-omit-frame-pointer -fsanitize=address,undefined,float-cast-overflow -fno-sanitize-recover=all

$(B)/host/motor_ctrl: $(HOST_SRC) $(HDRS) Makefile
	@mkdir -p $(@D)
	$(CC) $(HOST_CFLAGS) -O2 -o $@ $(HOST_SRC) -lm

$(B)/host-asan/motor_ctrl: $(HOST_SRC) $(HDRS) Makefile
	@mkdir -p $(@D)
	$(CC) $(HOST_CFLAGS) $(ASAN_FLAGS) -o $@ $(HOST_SRC) -lm

$(B)/host/build_id.txt $(B)/host-asan/build_id.txt: $(HOST_SRC) $(HDRS) Makefile
	@mkdir -p $(@D)
	@echo $(HOST_ID) > $@

# The test library reports the host build id (HOST_ID), so it depends on what HOST_ID hashes.
$(B)/lib/libmc_core.so: $(CORE) board/testlib.c $(HOST_SRC) $(HDRS) Makefile
	@mkdir -p $(@D)
	$(CC) $(WARN) -Wno-missing-prototypes -O1 -g -fPIC -shared -DBUILD_ID=0x$(HOST_ID)u -o $@ $(CORE) board/testlib.c -lm

# The same library under ASan/UBSan; load it with LD_PRELOAD=$$(gcc -print-file-name=libasan.so).
$(B)/lib-asan/libmc_core.so: $(CORE) board/testlib.c $(HOST_SRC) $(HDRS) Makefile
	@mkdir -p $(@D)
	$(CC) $(WARN) -Wno-missing-prototypes $(ASAN_FLAGS) -fPIC -shared -DBUILD_ID=0x$(HOST_ID)u -o $@ $(CORE) board/testlib.c -lm

$(B)/tools/frametool: tests/frametool.c protocol.c protocol.h cobs.c cobs.h Makefile
	@mkdir -p $(@D)
	$(CC) $(WARN) -O2 -o $@ tests/frametool.c protocol.c cobs.c

$(B)/tools/frametool-asan: tests/frametool.c protocol.c protocol.h cobs.c cobs.h Makefile
	@mkdir -p $(@D)
	$(CC) $(WARN) $(ASAN_FLAGS) -o $@ tests/frametool.c protocol.c cobs.c

$(B)/fuzz/fuzz_frames: fuzz/fuzz_frames.c $(CORE) board/testlib.c $(HDRS) Makefile
	@mkdir -p $(@D)
	$(CLANG) $(WARN) -Wno-missing-prototypes -O1 -g -fsanitize=fuzzer,address,undefined,float-cast-overflow \
	    -fno-sanitize-recover=all -o $@ fuzz/fuzz_frames.c $(CORE) board/testlib.c -lm

# ---- STM32F405 -------------------------------------------------------------------------------
ARCH     := -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16
STM_CFLAGS := $(ARCH) $(WARN) -Os -g -ffunction-sections -fdata-sections -ffreestanding \
              -fno-common -DBUILD_ID=0x$(STM_ID)u
STM_LDFLAGS := -T board/stm32f405.ld -nostartfiles --specs=nano.specs --specs=nosys.specs \
               -Wl,--gc-sections -Wl,-Map=$(B)/stm32f405/motor_ctrl.map -Wl,--print-memory-usage

check-cross:
	@command -v $(CROSS)gcc >/dev/null 2>&1 || { \
	    echo "mcu: $(CROSS)gcc not found: install the ARM toolchain (Debian: apt-get install" \
	         "gcc-arm-none-eabi libnewlib-arm-none-eabi, or run 'make deps' at the top level)" >&2; exit 1; }

$(B)/stm32f405/motor_ctrl.elf: $(STM_SRC) $(HDRS) board/stm32f405.ld board/stm32f405_regs.h Makefile
	@mkdir -p $(@D)
	$(CROSS)gcc $(STM_CFLAGS) $(STM_LDFLAGS) -o $@ $(STM_SRC) -lm
	$(CROSS)objcopy -O binary $@ $(B)/stm32f405/motor_ctrl.bin
	$(CROSS)objcopy -O ihex $@ $(B)/stm32f405/motor_ctrl.hex
	$(CROSS)size $@ | tee $(B)/stm32f405/size.txt

$(B)/stm32f405/build_id.txt: $(STM_SRC) $(HDRS) board/stm32f405.ld board/stm32f405_regs.h Makefile
	@mkdir -p $(@D)
	@echo $(STM_ID) > $@

# QEMU netduinoplus2: the STM32 board file with -DBOARD_QEMU plus the USART2 plant port.
QEMU_SRC := $(STM_SRC) board/netduinoplus2.c
QEMU_ID := $(call id_of,$(QEMU_SRC) $(HDRS) board/stm32f405.ld board/stm32f405_regs.h board/netduinoplus2.h Makefile,netduinoplus2)
$(B)/netduinoplus2/motor_ctrl.elf: $(QEMU_SRC) $(HDRS) board/stm32f405.ld board/stm32f405_regs.h board/netduinoplus2.h Makefile
	@mkdir -p $(@D)
	$(CROSS)gcc $(filter-out -DBUILD_ID=%,$(STM_CFLAGS)) -DBUILD_ID=0x$(QEMU_ID)u -DBOARD_QEMU \
	    -DBOARD_ID=BOARD_NETDUINOPLUS2 -T board/stm32f405.ld -nostartfiles --specs=nano.specs \
	    --specs=nosys.specs -Wl,--gc-sections -Wl,-Map=$(B)/netduinoplus2/motor_ctrl.map -o $@ $(QEMU_SRC) -lm
	$(CROSS)objcopy -O binary $@ $(B)/netduinoplus2/motor_ctrl.bin
	$(CROSS)size $@ | tee $(B)/netduinoplus2/size.txt

$(B)/netduinoplus2/build_id.txt: $(QEMU_SRC) $(HDRS) board/stm32f405.ld board/stm32f405_regs.h board/netduinoplus2.h Makefile
	@mkdir -p $(@D)
	@echo $(QEMU_ID) > $@

# The HIL build for a real STM32F405 board: the chip's clocks, pins, IWDG and CAN, with the plant
# port of the QEMU variant on USART2 (PA2/PA3, 921600 baud): docs/hil.md "With your board".
HIL_ID := $(call id_of,$(QEMU_SRC) $(HDRS) board/stm32f405.ld board/stm32f405_regs.h board/netduinoplus2.h Makefile,hil)
$(B)/hil/motor_ctrl.elf: $(QEMU_SRC) $(HDRS) board/stm32f405.ld board/stm32f405_regs.h board/netduinoplus2.h Makefile
	@mkdir -p $(@D)
	$(CROSS)gcc $(filter-out -DBUILD_ID=%,$(STM_CFLAGS)) -DBUILD_ID=0x$(HIL_ID)u -DBOARD_HIL \
	    -DBOARD_ID=BOARD_STM32F405_HIL -T board/stm32f405.ld -nostartfiles --specs=nano.specs \
	    --specs=nosys.specs -Wl,--gc-sections -Wl,-Map=$(B)/hil/motor_ctrl.map -o $@ $(QEMU_SRC) -lm
	$(CROSS)objcopy -O binary $@ $(B)/hil/motor_ctrl.bin
	$(CROSS)objcopy -O ihex $@ $(B)/hil/motor_ctrl.hex
	$(CROSS)size $@ | tee $(B)/hil/size.txt

$(B)/hil/build_id.txt: $(QEMU_SRC) $(HDRS) board/stm32f405.ld board/stm32f405_regs.h board/netduinoplus2.h Makefile
	@mkdir -p $(@D)
	@echo $(HIL_ID) > $@

clean:
	rm -rf $(B)
