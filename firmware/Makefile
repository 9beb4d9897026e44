# triax reference firmware (docs/firmware.md).
#
#   make host-test   the portable core with the host compiler (-Wall -Wextra -Werror, cppcheck,
#                    gcc -fanalyzer), the generated headers checked against the Python
#                    declarations, and the pytest host tests (tests/test_firmware_host.py)
#   make host-check  all of host-test but the pytest tests (which the whole suite runs)
#   make             the board image for the STM32F405: build/board/triax-fw.elf and .bin
#   make qemu        the SENSOR=emulated image run on QEMU's netduinoplus2, USART1 on stdio
#   make cost        the per-update instruction count of each filter, from QEMU (-icount)
#
# Variables: SENSOR=adis16405|emulated, FILTER=ekf_dcm_ext|eskf, RATE_MHZ (sample rate in mHz;
# emulated only, the real sensor's is SMPL_PRD's), SMPL_PRD (ADIS16405: 1638.4/(SMPL_PRD+1) Hz),
# BAUD, SCENARIO (emulated), TX=dma|poll.

.DEFAULT_GOAL := all

PYTHON ?= $(shell test -x ../.venv/bin/python && echo ../.venv/bin/python || echo python3)
CC ?= cc
BUILD ?= build
SENSOR ?= adis16405
FILTER ?= ekf_dcm_ext
RATE_MHZ ?= 100000
SMPL_PRD ?= 15
BAUD ?= 921600
SCENARIO ?= 4
TX ?= $(if $(filter emulated,$(SENSOR)),poll,dma)
QEMU ?= qemu-system-arm

CORE_SRC := core/kernels.c core/eskf.c core/dcm_ext.c core/filter.c core/protocol.c core/profile.c \
            core/adis16405.c
CORE_HDR := $(wildcard core/*.h core/gen/*.h)
WARN := -std=c99 -Wall -Wextra -Werror -Wshadow -Wdouble-promotion -Wstrict-prototypes \
        -Wmissing-prototypes -Wpointer-arith -Wcast-qual
HOST_CFLAGS := $(WARN) -O2 -g -fPIC -fno-math-errno -D_DEFAULT_SOURCE

# ---- the host build ------------------------------------------------------------------------
HOST_LIB := $(BUILD)/host/libtriax_fw.so

$(HOST_LIB): $(CORE_SRC) host/fwhost.c $(CORE_HDR)
	@mkdir -p $(dir $@)
	$(CC) $(HOST_CFLAGS) -shared -o $@ $(CORE_SRC) host/fwhost.c -lm

host-lib: $(HOST_LIB)

gen:
	$(PYTHON) tools/gen_headers.py

gen-check:
	$(PYTHON) tools/gen_headers.py --check

analyze:
	cppcheck --quiet --error-exitcode=1 --enable=warning,portability --std=c99 \
	    --suppress=missingIncludeSystem --inline-suppr -I core core host board/stm32f405
	$(CC) $(WARN) -O1 -fanalyzer -fsyntax-only $(CORE_SRC) host/fwhost.c
	$(CC) $(WARN) -O1 -fanalyzer -fsyntax-only -DFW_HOST_MODEL -I core \
	    board/stm32f405/drivers.c host/regmodel.c

$(BUILD)/host/regmodel: board/stm32f405/drivers.c board/stm32f405/drivers.h \
        board/stm32f405/regs.h host/regmodel.c
	@mkdir -p $(dir $@)
	$(CC) $(HOST_CFLAGS) -DFW_HOST_MODEL -I core -o $@ board/stm32f405/drivers.c host/regmodel.c

host-check: gen-check $(HOST_LIB) analyze $(BUILD)/host/regmodel
	$(BUILD)/host/regmodel

host-test: host-check
	$(PYTHON) -m pytest -q --rootdir=.. -c ../pyproject.toml ../tests/test_firmware_host.py

VARIANT_DIR := $(if $(filter emulated,$(SENSOR)),emulated,board)$(if $(BENCH),-bench,)

# ---- the board build -----------------------------------------------------------------------
ARM_CC := arm-none-eabi-gcc
ARM_SIZE := arm-none-eabi-size
ARM_OBJCOPY := arm-none-eabi-objcopy
MCU := -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard
SENSOR_DEF := $(if $(filter emulated,$(SENSOR)),-DFW_SENSOR_EMULATED=1,-DFW_SENSOR_EMULATED=0)
FILTER_DEF := $(if $(filter eskf,$(FILTER)),-DFW_FILTER=FW_FILTER_ESKF,\
                -DFW_FILTER=FW_FILTER_EKF_DCM_EXT)
BOARD_DEFS := $(SENSOR_DEF) $(FILTER_DEF) -DFW_RATE_MHZ=$(RATE_MHZ)u -DFW_SMPL_PRD=$(SMPL_PRD) \
              -DFW_BAUD=$(BAUD) -DFW_SCENARIO=$(SCENARIO) \
              -DFW_TX_DMA=$(if $(filter dma,$(TX)),1,0) $(EXTRA_DEFS)
ARM_CFLAGS := $(MCU) $(WARN) -O2 -g -ffunction-sections -fdata-sections -fno-math-errno \
              -ffreestanding -fno-common $(BOARD_DEFS) -I core
ARM_LDFLAGS := $(MCU) -T board/stm32f405/stm32f405.ld -nostartfiles -Wl,--gc-sections \
               --specs=nano.specs --specs=nosys.specs -Wl,-Map=$(BUILD)/$(VARIANT_DIR)/triax-fw.map
BOARD_SRC := board/stm32f405/startup.c board/stm32f405/drivers.c board/stm32f405/main.c \
             $(CORE_SRC)

ELF := $(BUILD)/$(VARIANT_DIR)/triax-fw.elf

all: $(ELF)

$(ELF): $(BOARD_SRC) $(CORE_HDR) $(wildcard board/stm32f405/*.h) board/stm32f405/stm32f405.ld
	@mkdir -p $(dir $@)
	$(ARM_CC) $(ARM_CFLAGS) $(ARM_LDFLAGS) -o $@ $(BOARD_SRC) -lm
	$(ARM_OBJCOPY) -O binary $@ $(@:.elf=.bin)
	$(ARM_SIZE) $@

emulated:
	$(MAKE) SENSOR=emulated

qemu: emulated
	$(QEMU) -M netduinoplus2 -nographic -serial stdio -monitor none \
	    -kernel $(BUILD)/emulated/triax-fw.elf

cost:
	$(MAKE) SENSOR=emulated BENCH=1 EXTRA_DEFS="-DFW_BENCH=1 -Wno-unused-function"
	$(PYTHON) tools/cost.py $(BUILD)/emulated-bench/triax-fw.elf

size: all emulated
	$(ARM_SIZE) $(BUILD)/board/triax-fw.elf $(BUILD)/emulated/triax-fw.elf

clean:
	rm -rf $(BUILD)

.PHONY: all host-lib gen gen-check analyze host-check host-test emulated qemu cost size clean
