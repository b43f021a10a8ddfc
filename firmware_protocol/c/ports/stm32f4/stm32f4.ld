/* stm32f4.ld - STM32F405xG/F407xG: 1 MB flash at 0x08000000, 128 KB SRAM1+SRAM2
 * at 0x20000000 (RM0090 §2.3 table 1, §2.4 figure 3). The 64 KB CCM RAM is not
 * used. The stack grows down from the top of SRAM; the port has no heap. */
ENTRY(Reset_Handler)

MEMORY
{
    FLASH (rx) : ORIGIN = 0x08000000, LENGTH = 1024K
    RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = 128K
}

_estack = ORIGIN(RAM) + LENGTH(RAM);
_min_stack = 4K; /* the link fails if .data + .bss leave less than this */

SECTIONS
{
    .isr_vector : { KEEP(*(.isr_vector)) } > FLASH
    .text : { *(.text*) *(.rodata*) . = ALIGN(4); } > FLASH
    .ARM.exidx : { *(.ARM.exidx*) } > FLASH
    _sidata = LOADADDR(.data);
    .data : { _sdata = .; *(.data*) . = ALIGN(4); _edata = .; } > RAM AT > FLASH
    .bss (NOLOAD) : { _sbss = .; *(.bss*) *(COMMON) . = ALIGN(4); _ebss = .; } > RAM
    .noinit (NOLOAD) : { *(.noinit*) . = ALIGN(4); } > RAM
    ASSERT(_ebss + SIZEOF(.noinit) + _min_stack <= _estack, "stm32f4.ld: no room left for the stack")
    /DISCARD/ : { *(.ARM.attributes) *(.comment) }
}
