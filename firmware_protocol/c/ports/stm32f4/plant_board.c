/*
 * plant_board.c - the plant side of a real STM32F405/F407 board: encoder
 * timers, amplifier enable lines, limit switches and the setpoint DAC.
 *
 * Pin map (DS8626 table 9 for the alternate functions):
 *   axis 0 encoder  TIM2 (32 bit)  PA0 = CH1 (A), PA1 = CH2 (B), AF1
 *   axis 1 encoder  TIM3 (16 bit)  PA6 = CH1, PA7 = CH2, AF2
 *   axis 2 encoder  TIM4 (16 bit)  PB6 = CH1, PB7 = CH2, AF2
 *   axis 3 encoder  TIM8 (16 bit)  PC6 = CH1, PC7 = CH2, AF3
 *   enable, axis a  PC0 + a        push-pull output, high = enabled; fit an
 *                                  external pull-down so reset = disabled
 *   limit min, a    PB12 + a       input, pull-up; switch normally closed to
 *   limit max, a    PC8 + a        GND: pressed or a broken wire reads 1
 *   setpoint, ax 0  PA4 = DAC1     0..3.3 V, mid-scale = zero velocity
 *
 * Encoders: encoder mode 3 (x4, RM0090 §18.3.16), input filter 4 (f_DTS/2,
 * N=6) against noise. The 16-bit counts are extended in software each tick
 * (an axis must move less than 32768 counts per millisecond).
 * Setpoint: the DAC holds a velocity reference for a velocity-mode amplifier;
 * in acceleration mode the tick integrates the setpoint, in velocity mode it
 * slews to it at BOARD_AMAX_UMPS2; both clamp at +-BOARD_VMAX_UMPS.
 */
#include "board.h"
#include "stm32f4_regs.h"

#ifndef BOARD_VMAX_UMPS
#define BOARD_VMAX_UMPS 1000000l /* 1 m/s = full DAC swing */
#endif
#ifndef BOARD_AMAX_UMPS2
#define BOARD_AMAX_UMPS2 20000000l /* 20 m/s^2 */
#endif

static const uint32_t enc_timer[HIL_AXIS_COUNT] = {PERIPH_TIM2, PERIPH_TIM3, PERIPH_TIM4,
                                                   PERIPH_TIM8};
static int32_t enc_count[HIL_AXIS_COUNT]; /* extended counts (axes 1..3) */
static uint16_t enc_last[HIL_AXIS_COUNT];
static uint8_t enabled_mask;
static uint8_t mode0;
static int32_t setpoint0;
static int32_t vref0_umps;

static void pin_mode(uint32_t port, uint32_t pin, uint32_t mode)
{
    GPIO_MODER(port) = (GPIO_MODER(port) & ~(3u << (2u * pin))) | (mode << (2u * pin));
}

static void pin_af(uint32_t port, uint32_t pin, uint32_t af)
{
    pin_mode(port, pin, GPIO_MODE_AF);
    if (pin < 8u) {
        GPIO_AFRL(port) = (GPIO_AFRL(port) & ~(0xFu << (4u * pin))) | (af << (4u * pin));
    } else {
        GPIO_AFRH(port) =
            (GPIO_AFRH(port) & ~(0xFu << (4u * (pin - 8u)))) | (af << (4u * (pin - 8u)));
    }
}

static void pin_pull(uint32_t port, uint32_t pin, uint32_t pull)
{
    GPIO_PUPDR(port) = (GPIO_PUPDR(port) & ~(3u << (2u * pin))) | (pull << (2u * pin));
}

static void encoder_init(uint32_t tim, uint32_t arr)
{
    TIM_CR1(tim) = 0u;
    TIM_SMCR(tim) = TIM_SMCR_SMS_ENCODER3;
    /* CC1S = CC2S = 01 (TI1, TI2), IC1F = IC2F = 0100 */
    TIM_CCMR1(tim) = (1u << 0) | (4u << 4) | (1u << 8) | (4u << 12);
    TIM_CCER(tim) = 0u; /* rising edges, not inverted */
    TIM_PSC(tim) = 0u;
    TIM_ARR(tim) = arr;
    TIM_EGR(tim) = TIM_EGR_UG;
    TIM_CNT(tim) = 0u;
    TIM_CR1(tim) = TIM_CR1_CEN;
}

static void dac_write(int32_t vref_umps)
{
    int32_t code = 2048 + (int32_t)(((int64_t)vref_umps * 2047) / BOARD_VMAX_UMPS);
    DAC_DHR12R1 = (uint32_t)(code < 0 ? 0 : (code > 4095 ? 4095 : code));
}

void plant_init(void)
{
    uint32_t a;
    RCC_AHB1ENR |= RCC_AHB1ENR_GPIOAEN | RCC_AHB1ENR_GPIOBEN | RCC_AHB1ENR_GPIOCEN;
    /* Enable lines first: low, then outputs (they were inputs, the external
     * pull-down held them low). */
    GPIO_BSRR(PERIPH_GPIOC) = 0xFu << 16;
    for (a = 0u; a < HIL_AXIS_COUNT; a++) {
        pin_mode(PERIPH_GPIOC, a, GPIO_MODE_OUT);
        pin_mode(PERIPH_GPIOB, 12u + a, GPIO_MODE_IN);
        pin_pull(PERIPH_GPIOB, 12u + a, GPIO_PULL_UP);
        pin_mode(PERIPH_GPIOC, 8u + a, GPIO_MODE_IN);
        pin_pull(PERIPH_GPIOC, 8u + a, GPIO_PULL_UP);
    }
    RCC_APB1ENR |= RCC_APB1ENR_TIM2EN | RCC_APB1ENR_TIM3EN | RCC_APB1ENR_TIM4EN | RCC_APB1ENR_DACEN;
    RCC_APB2ENR |= RCC_APB2ENR_TIM8EN;
    pin_af(PERIPH_GPIOA, 0u, AF_TIM1_2);
    pin_af(PERIPH_GPIOA, 1u, AF_TIM1_2);
    pin_af(PERIPH_GPIOA, 6u, AF_TIM3_5);
    pin_af(PERIPH_GPIOA, 7u, AF_TIM3_5);
    pin_af(PERIPH_GPIOB, 6u, AF_TIM3_5);
    pin_af(PERIPH_GPIOB, 7u, AF_TIM3_5);
    pin_af(PERIPH_GPIOC, 6u, AF_TIM8_11);
    pin_af(PERIPH_GPIOC, 7u, AF_TIM8_11);
    encoder_init(PERIPH_TIM2, 0xFFFFFFFFu);
    for (a = 1u; a < HIL_AXIS_COUNT; a++) {
        encoder_init(enc_timer[a], 0xFFFFu);
    }
    pin_mode(PERIPH_GPIOA, 4u, GPIO_MODE_ANALOG);
    DAC_CR = DAC_CR_EN1;
    dac_write(0);
}

uint8_t plant_read_limits(void *ctx)
{
    uint32_t b = GPIO_IDR(PERIPH_GPIOB);
    uint32_t c = GPIO_IDR(PERIPH_GPIOC);
    (void)ctx;
    return (uint8_t)(((b >> 12) & 0xFu) | (((c >> 8) & 0xFu) << 4));
}

void plant_latch_encoders(void *ctx, int32_t counts[HIL_AXIS_COUNT])
{
    uint16_t raw[HIL_AXIS_COUNT];
    uint32_t a;
    uint32_t c0;
    (void)ctx;
    /* Back to back, a few hundred ns apart (we run at the card's priority). */
    c0 = TIM_CNT(PERIPH_TIM2);
    for (a = 1u; a < HIL_AXIS_COUNT; a++) {
        raw[a] = (uint16_t)TIM_CNT(enc_timer[a]);
    }
    counts[0] = (int32_t)c0;
    for (a = 1u; a < HIL_AXIS_COUNT; a++) {
        counts[a] = enc_count[a] + (int16_t)(uint16_t)(raw[a] - enc_last[a]);
    }
}

void plant_drive_enable(void *ctx, uint8_t axis, bool enable)
{
    (void)ctx;
    if (axis >= HIL_AXIS_COUNT) {
        return;
    }
    if (enable) {
        if (axis == 0u && !(enabled_mask & 1u)) {
            vref0_umps = 0; /* bumpless: from standstill of the reference */
        }
        enabled_mask |= (uint8_t)(1u << axis);
        GPIO_BSRR(PERIPH_GPIOC) = 1u << axis;
    } else {
        GPIO_BSRR(PERIPH_GPIOC) = 1u << (16u + axis);
        enabled_mask &= (uint8_t)~(1u << axis);
        if (axis == 0u) {
            vref0_umps = 0;
            dac_write(0);
        }
    }
}

void plant_drive_setpoint(void *ctx, uint8_t axis, uint8_t mode, int32_t setpoint_micro)
{
    (void)ctx;
    if (axis == 0u) {
        mode0 = mode;
        setpoint0 = setpoint_micro;
    }
}

void plant_event(void *ctx, const hil_event_t *event)
{
    (void)ctx;
    (void)event; /* a port with a log ring copies it here; never printed from the ISR */
}

static int32_t clamp(int32_t v, int32_t lim)
{
    return v > lim ? lim : (v < -lim ? -lim : v);
}

void plant_tick(uint32_t now_us)
{
    uint32_t a;
    (void)now_us;
    for (a = 1u; a < HIL_AXIS_COUNT; a++) {
        uint16_t raw = (uint16_t)TIM_CNT(enc_timer[a]);
        enc_count[a] += (int16_t)(uint16_t)(raw - enc_last[a]);
        enc_last[a] = raw;
    }
    if (!(enabled_mask & 1u)) {
        return;
    }
    if (mode0 == HIL_MODE_ACCELERATION) {
        vref0_umps = clamp(vref0_umps + setpoint0 / (int32_t)BOARD_TICK_HZ, BOARD_VMAX_UMPS);
    } else {
        int32_t step = (int32_t)(BOARD_AMAX_UMPS2 / (int32_t)BOARD_TICK_HZ);
        int32_t target = clamp(setpoint0, BOARD_VMAX_UMPS);
        vref0_umps += clamp(target - vref0_umps, step);
    }
    dac_write(vref0_umps);
}

void plant_on_rx(const hil_frame_t *frame)
{
    (void)frame;
}

uint32_t plant_wait_counts(void)
{
    return 0u; /* nothing waits on the board */
}

void plant_all_off(uint8_t reason)
{
    (void)reason;
    GPIO_BSRR(PERIPH_GPIOC) = 0xFu << 16;
    enabled_mask = 0u;
    dac_write(0);
}
