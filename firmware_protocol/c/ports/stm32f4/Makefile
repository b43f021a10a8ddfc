# Makefile - the STM32F405/F407 images of the card firmware (arm-none-eabi-gcc).
#
#   make            the three images below, in $(OUT) (default: build/)
#   make pil        hil-stm32f4-pil.elf: USART1 transport, plant by semihosting (QEMU netduinoplus2)
#   make serial     hil-stm32f4-serial.elf: a real board on USART1 (PA9/PA10)
#   make can        hil-stm32f4-can.elf: a real board on CAN1 (PB8/PB9)
#   make NODE_ID=3 HSE_HZ=12000000 ...   the card's node id, the board's crystal
#
# Warnings are errors, with tools/cross_compile.sh's flags; -fstack-usage and
# the call graph give the worst stack (tools/cross_compile.sh reports it).
CROSS ?= arm-none-eabi-
CC := $(CROSS)gcc
OBJCOPY := $(CROSS)objcopy
OUT ?= build
NODE_ID ?= 1
HSE_HZ ?= 8000000
CORE := ../..

WARN := -std=c99 -pedantic -Wall -Wextra -Werror -Wconversion -Wsign-conversion -Wshadow \
        -Wstrict-prototypes -Wmissing-prototypes
MCU := -mcpu=cortex-m4 -mthumb -Os -ffreestanding -ffunction-sections -fdata-sections \
       -fstack-usage -fcallgraph-info=su
CFLAGS := $(MCU) $(WARN) -I$(CORE) -I. -DBOARD_NODE_ID=$(NODE_ID)u -DBOARD_HSE_HZ=$(HSE_HZ)u
LDFLAGS := -mcpu=cortex-m4 -mthumb -nostartfiles --specs=nano.specs \
           -Wl,--gc-sections -Wl,--no-warn-rwx-segments

COMMON := startup.c main.c $(CORE)/hil_protocol.c $(CORE)/hil_card.c
HEADERS := $(wildcard *.h) $(CORE)/hil_card.h $(CORE)/hil_protocol.h

.PHONY: all pil serial can clean
all: pil serial can
pil: $(OUT)/hil-stm32f4-pil.elf
serial: $(OUT)/hil-stm32f4-serial.elf
can: $(OUT)/hil-stm32f4-can.elf

# One object directory per image: the same source builds with other defines.
define image
$(OUT)/hil-stm32f4-$(1).elf: $(COMMON) $(2) $(HEADERS) stm32f4.ld Makefile
	@mkdir -p $(OUT)/$(1)
	cd $(OUT)/$(1) && for src in $(COMMON) $(2); do \
	    $(CC) $(CFLAGS) $(3) -I$(CURDIR) -I$(CURDIR)/$(CORE) -c $(CURDIR)/$$$$src \
	        -o $$$$(basename $$$$src .c).o || exit 1; done
	$(CC) $(LDFLAGS) -T$(CURDIR)/stm32f4.ld -Wl,-Map=$(OUT)/hil-stm32f4-$(1).map \
	    -o $$@ $(OUT)/$(1)/*.o
	$(OBJCOPY) -O binary $$@ $(OUT)/hil-stm32f4-$(1).bin
endef

$(eval $(call image,pil,uart_transport.c plant_pil.c,-DBOARD_PIL -DBOARD_NO_IWDG))
$(eval $(call image,serial,uart_transport.c plant_board.c,))
$(eval $(call image,can,can_transport.c plant_board.c,))

clean:
	rm -rf $(OUT)
