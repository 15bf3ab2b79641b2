# firmware_bridge: the ECP-210 interface board firmware core, built and tested on the host, and
# the STM32F407 firmware image.
#
#   make test      build and run the host unit tests (gcc -std=c99 -Wall -Wextra -Werror -pedantic)
#   make lib       build/libecpfw.so: the core as a shared library, for hil/fwcore.py (ctypes)
#   make bench     median time of one board tick (decode a command, watchdog, limits, telemetry)
#   make sanitize  the unit tests again under AddressSanitizer + UndefinedBehaviorSanitizer
#   make fuzz      libFuzzer harness (needs clang); FUZZ_SECONDS=20 by default, from the seeds in
#                  tests/fuzz_seeds (written by tests/fuzz_seeds.py) and what earlier runs found
#   make check-board  syntax check of the portable board main loop against board/board.h
#   make all       test + lib + check-board
#   make stm32     the STM32F407 firmware image: build/stm32f4/ecp210_fw.elf, .bin, .map
#   make stm32-check  stm32, then check the image (vector table, tick vector, no allocator, sizes)
#   make test-cm4  the host unit tests built for Cortex-M4 and run in QEMU (mps2-an386)
#   make bench-cm4 the tick benchmark on that emulated Cortex-M4, in instructions per tick
#
# Only stm32, stm32-check and test-cm4 need the target toolchain (apt-get install gcc-arm-none-eabi
# libnewlib-arm-none-eabi; test-cm4 also qemu-system-arm); everything else builds with the host compiler.

ifeq ($(origin CC),default)
CC = gcc
endif
CLANG ?= clang
BUILD ?= build
FUZZ_SECONDS ?= 20

STD_FLAGS := -std=c99 -Wall -Wextra -Werror -pedantic
EXTRA_WARN := -Wshadow -Wstrict-prototypes -Wmissing-prototypes -Wcast-qual -Wundef -Wconversion -Wsign-conversion
OPT ?= -O2 -g
CFLAGS_ALL := $(STD_FLAGS) $(EXTRA_WARN) $(OPT) -Icore
# The test sources use a few plain int/size_t conversions in CHECK macros; keep them strict
# but without -Wconversion noise.
TEST_CFLAGS := $(STD_FLAGS) $(OPT) -Icore -Itests

CORE_SRC := core/cobs.c core/crc.c core/proto.c core/proto_can.c core/encoder.c core/ecpfw.c
CORE_HDR := $(wildcard core/*.h)
CORE_OBJ := $(patsubst core/%.c,$(BUILD)/obj/%.o,$(CORE_SRC))

.PHONY: all test lib bench sanitize fuzz fuzz-if-available check-board stm32 stm32-check stm32-toolchain test-cm4 bench-cm4 clean

all: test lib check-board

$(BUILD):
	mkdir -p $(BUILD)

$(BUILD)/obj/%.o: core/%.c $(CORE_HDR)
	@mkdir -p $(BUILD)/obj
	$(CC) $(CFLAGS_ALL) -c $< -o $@

$(BUILD)/test_core: tests/test_core.c tests/harness.h $(CORE_OBJ) | $(BUILD)
	$(CC) $(TEST_CFLAGS) -o $@ tests/test_core.c $(CORE_OBJ)

test: $(BUILD)/test_core
	$(BUILD)/test_core

$(BUILD)/libecpfw.so: $(CORE_SRC) $(CORE_HDR) | $(BUILD)
	$(CC) $(CFLAGS_ALL) -fPIC -shared -fvisibility=default -o $@ $(CORE_SRC)

lib: $(BUILD)/libecpfw.so

$(BUILD)/bench: tests/bench.c $(CORE_SRC) $(CORE_HDR) | $(BUILD)
	$(CC) $(STD_FLAGS) -O2 -Icore -o $@ tests/bench.c $(CORE_SRC)

bench: $(BUILD)/bench
	$(BUILD)/bench

$(BUILD)/test_core_san: tests/test_core.c tests/harness.h $(CORE_SRC) $(CORE_HDR) | $(BUILD)
	$(CC) $(TEST_CFLAGS) -O1 -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -o $@ tests/test_core.c $(CORE_SRC)

sanitize: $(BUILD)/test_core_san
	$(BUILD)/test_core_san

$(BUILD)/fuzz_rx: tests/fuzz_rx.c $(CORE_SRC) $(CORE_HDR) | $(BUILD)
	@command -v $(CLANG) >/dev/null 2>&1 || { echo "make fuzz: '$(CLANG)' not found (apt-get install clang); the deterministic stress tests in 'make test' still run" >&2; exit 1; }
	$(CLANG) -std=c99 -Wall -Wextra -Werror -g -O1 -Icore -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -o $@ tests/fuzz_rx.c $(CORE_SRC)

# The fuzz run of `make test` (top level): where clang and its fuzzer runtime are installed, else a
# note saying so (an error when ECP_RT_REQUIRE_TARGET_TOOLS=1, as in CI).
fuzz-if-available: | $(BUILD)
	@if printf 'int LLVMFuzzerTestOneInput(const unsigned char *d, unsigned long n) { (void)d; (void)n; return 0; }\n' | \
	    $(CLANG) -fsanitize=fuzzer,address -x c - -o $(BUILD)/.fuzz_probe >/dev/null 2>&1; then \
	    $(MAKE) --no-print-directory fuzz FUZZ_SECONDS=$(FUZZ_SECONDS); \
	elif [ "$$ECP_RT_REQUIRE_TARGET_TOOLS" = 1 ]; then \
	    echo "fuzz: clang with its fuzzer runtime is required here (apt-get install clang libclang-rt-14-dev)" >&2; exit 1; \
	else \
	    echo "fuzz: skipped, no clang with its fuzzer runtime (apt-get install clang libclang-rt-14-dev)"; \
	fi

fuzz: $(BUILD)/fuzz_rx
	mkdir -p $(BUILD)/corpus
	$(BUILD)/fuzz_rx -max_total_time=$(FUZZ_SECONDS) -max_len=512 -print_final_stats=1 $(BUILD)/corpus tests/fuzz_seeds

check-board:
	$(CC) $(STD_FLAGS) $(EXTRA_WARN) -fsyntax-only -Icore -Iboard board/main.c

# STM32F407 reference port (board/stm32f4/): the core, the portable main loop and the port,
# with the same strict warnings as the host build, into a linked, allocation-free image.
ARM_PREFIX ?= arm-none-eabi-
ARM_CC := $(ARM_PREFIX)gcc
PYTHON ?= python3
STM32_BUILD := $(BUILD)/stm32f4
STM32_ELF := $(STM32_BUILD)/ecp210_fw.elf
STM32_LD := board/stm32f4/stm32f407vg.ld
STM32_SRC := $(wildcard board/stm32f4/*.c) board/main.c $(CORE_SRC)
STM32_OBJ := $(patsubst %.c,$(STM32_BUILD)/obj/%.o,$(STM32_SRC))
STM32_HDR := $(CORE_HDR) board/board.h $(wildcard board/stm32f4/*.h)
STM32_ARCH := -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard
STM32_CFLAGS := $(STD_FLAGS) $(EXTRA_WARN) $(STM32_ARCH) -Os -g -ffunction-sections -fdata-sections \
	-Icore -Iboard -Iboard/stm32f4

stm32-toolchain:
	@command -v $(ARM_CC) >/dev/null 2>&1 && test -f "$$($(ARM_CC) $(STM32_ARCH) -print-file-name=libc.a)" || \
	{ echo "make stm32: $(ARM_CC) with newlib not found; install it: apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi" >&2; exit 1; }

$(STM32_BUILD)/obj/%.o: %.c $(STM32_HDR) | stm32-toolchain
	@mkdir -p $(@D)
	$(ARM_CC) $(STM32_CFLAGS) -c $< -o $@

$(STM32_ELF): $(STM32_OBJ) $(STM32_LD) | stm32-toolchain
	$(ARM_CC) $(STM32_ARCH) -nostartfiles -T $(STM32_LD) -Wl,--gc-sections \
		-Wl,-Map=$(STM32_BUILD)/ecp210_fw.map -o $@ $(STM32_OBJ)

$(STM32_BUILD)/ecp210_fw.bin: $(STM32_ELF)
	$(ARM_PREFIX)objcopy -O binary $< $@

stm32: $(STM32_ELF) $(STM32_BUILD)/ecp210_fw.bin
	$(ARM_PREFIX)size $(STM32_ELF)

stm32-check: stm32
	$(PYTHON) board/stm32f4/check_image.py --prefix $(ARM_PREFIX) $(STM32_ELF)

# The host unit tests again on an emulated Cortex-M4 (QEMU's mps2-an386, newlib semihosting for
# stdio and the exit status), linked with the very core objects of the STM32 image: the target's
# 32-bit size_t, unsigned char, calling convention and FPU, not only the host's.
QEMU_ARM ?= qemu-system-arm
CM4_BUILD := $(BUILD)/cm4
CM4_ELF := $(CM4_BUILD)/test_core.elf
CM4_CORE_OBJ := $(patsubst %.c,$(STM32_BUILD)/obj/%.o,$(CORE_SRC))
CM4_LD := tests/qemu_mps2/mps2_an386.ld

$(CM4_ELF): tests/test_core.c tests/harness.h tests/qemu_mps2/startup.c $(CM4_LD) $(CM4_CORE_OBJ) | stm32-toolchain
	@mkdir -p $(@D)
	$(ARM_CC) $(TEST_CFLAGS) $(STM32_ARCH) -Os --specs=rdimon.specs -T $(CM4_LD) -o $@ \
		tests/qemu_mps2/startup.c tests/test_core.c $(CM4_CORE_OBJ)

test-cm4: $(CM4_ELF)
	@command -v $(QEMU_ARM) >/dev/null 2>&1 || \
	{ echo "make test-cm4: $(QEMU_ARM) not found; install it: apt-get install qemu-system-arm" >&2; exit 1; }
	timeout 300 $(QEMU_ARM) -M mps2-an386 -nographic -monitor none -serial none \
		-semihosting-config enable=on,target=native -kernel $(CM4_ELF)

# The tick benchmark on the same emulated Cortex-M4, counting instructions (QEMU -icount).
CM4_BENCH := $(CM4_BUILD)/bench.elf

$(CM4_BENCH): tests/bench.c tests/qemu_mps2/startup.c $(CM4_LD) $(CM4_CORE_OBJ) | stm32-toolchain
	@mkdir -p $(@D)
	$(ARM_CC) $(STD_FLAGS) $(STM32_ARCH) -Os -DECPFW_BENCH_ICOUNT -Icore --specs=rdimon.specs -T $(CM4_LD) -o $@ \
		tests/qemu_mps2/startup.c tests/bench.c $(CM4_CORE_OBJ)

bench-cm4: $(CM4_BENCH)
	@command -v $(QEMU_ARM) >/dev/null 2>&1 || \
	{ echo "make bench-cm4: $(QEMU_ARM) not found; install it: apt-get install qemu-system-arm" >&2; exit 1; }
	timeout 300 $(QEMU_ARM) -M mps2-an386 -nographic -monitor none -serial none -icount shift=0 \
		-semihosting-config enable=on,target=native -kernel $(CM4_BENCH)

clean:
	rm -rf $(BUILD)
