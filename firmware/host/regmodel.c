/* The board's drivers (board/stm32f405/drivers.c, built with FW_HOST_MODEL) against a register
 * model of the parts QEMU does not emulate or that need a sensor: RCC/PLL and flash wait
 * states, SPI1 with an ADIS16405 behind it (its SCLK limits, stall times and burst protocol
 * checked), the timers' encoder mode and index capture, USART1 with DMA2 stream 7, EXTI and
 * SYSCFG. `make host-test` runs it; it prints "N passed, M failed" and exits non-zero on any
 * failure. */
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include "../board/stm32f405/drivers.h"
#include "../board/stm32f405/regs.h"

/* ---- the register file ---------------------------------------------------------------------- */
#define NREG 512
static struct {
    uint32_t addr, value;
} regs[NREG];
static int nregs;

static uint32_t *slot(uint32_t addr)
{
    for (int i = 0; i < nregs; i++) {
        if (regs[i].addr == addr) {
            return &regs[i].value;
        }
    }
    if (nregs == NREG) {
        fprintf(stderr, "register model full\n");
        return &regs[0].value;
    }
    regs[nregs].addr = addr;
    regs[nregs].value = 0;
    return &regs[nregs++].value;
}

static uint32_t peek(uint32_t addr)
{
    return *slot(addr);
}

/* ---- the world: time, the sensor, the encoders, the UART wire ----------------------------------- */
static double now_us;        /* advanced by reads of the µs clock and by SPI frames */
static int hse_works = 1;
static int cs_low;           /* ADIS16405 chip select */
static double cs_rise_us = -1e9, frame_end_us = -1e9;
static int in_burst, burst_index, frames_in_cs;
static uint16_t adis_regs[64];
static uint16_t adis_next_out;
static uint16_t burst_words[12];
static int violations;
static char violation[256];
static uint8_t wire[8192];
static size_t wire_n;
static int enc_pos[3];

static void violate(const char *what)
{
    violations++;
    snprintf(violation, sizeof(violation), "%s", what);
}

static double sclk_hz(void)
{
    uint32_t br = (peek(SPI_CR1(SPI1)) >> SPI_CR1_BR_SHIFT) & 7u;
    return 84e6 / (double)(2u << br);
}

static void adis_frame(uint16_t in)
{
    /* the timing of one 16-bit frame */
    uint32_t cr1 = peek(SPI_CR1(SPI1));
    if (!(cr1 & SPI_CR1_SPE) || (cr1 & (SPI_CR1_CPOL | SPI_CR1_CPHA)) !=
                                    (SPI_CR1_CPOL | SPI_CR1_CPHA) || !(cr1 & SPI_CR1_DFF)) {
        violate("SPI not in mode 3, 16-bit, enabled");
    }
    if (!cs_low) {
        violate("SPI frame with CS high");
    }
    int burst = in_burst || in == FW_ADIS_BURST_CMD;
    double limit = burst ? 1e6 : (adis_regs[0x36 / 2] & 0x7F) >= 0x0A ? 300e3 : 2e6;
    if (sclk_hz() > limit) {
        violate("SCLK above the datasheet's limit");
    }
    if (!in_burst && frames_in_cs == 0 && now_us - frame_end_us < FW_ADIS_STALL_US - 1e-6) {
        violate("stall between frames shorter than 75 us");
    }
    now_us += 16.0 / sclk_hz() * 1e6;
    frame_end_us = now_us;
    frames_in_cs++;
    /* the protocol: the answer to a read comes in the next frame; a burst streams 12 words */
    uint16_t out = adis_next_out;
    if (in_burst) {
        adis_next_out = burst_index < 11 ? burst_words[burst_index + 1] : 0;
        burst_index++;
    } else if (in == FW_ADIS_BURST_CMD) {
        in_burst = 1;
        burst_index = 0;
        adis_next_out = burst_words[0];
    } else if (in & 0x8000u) {
        uint8_t a = (in >> 8) & 0x7Fu;
        uint16_t *r = &adis_regs[a / 2];
        *r = (a & 1u) ? (uint16_t)((*r & 0x00FFu) | ((in & 0xFFu) << 8))
                      : (uint16_t)((*r & 0xFF00u) | (in & 0xFFu));
        adis_next_out = 0;
    } else {
        adis_next_out = adis_regs[((in >> 8) & 0x7Fu) / 2];
    }
    *slot(SPI_DR(SPI1)) = out;
    *slot(SPI_SR(SPI1)) |= SPI_SR_RXNE;
}

static void gpio_bsrr(uint32_t port, uint32_t v)
{
    if (port != GPIOA) {
        return;
    }
    if (v & (1u << (4 + 16))) {
        if (!cs_low && now_us - cs_rise_us < FW_ADIS_STALL_US - 1e-6 && cs_rise_us > 0) {
            violate("CS low again before the stall time");
        }
        cs_low = 1;
        frames_in_cs = 0;
    }
    if (v & (1u << 4)) {
        if (cs_low) {
            cs_rise_us = now_us;
            in_burst = 0;
        }
        cs_low = 0;
    }
}

static int enc_axis(uint32_t addr)
{
    uint32_t t = addr & ~0x3FFu;
    return t == TIM2 ? 0 : t == TIM3 ? 1 : t == TIM4 ? 2 : -1;
}

static int encoder_mode(int a)
{
    static const uint32_t tim[3] = {TIM2, TIM3, TIM4};
    uint32_t t = tim[a];
    return (peek(TIM_SMCR(t)) & 7u) == TIM_SMCR_SMS_ENCODER3 && (peek(TIM_CR1(t)) & TIM_CR1_CEN) &&
           (peek(TIM_CCMR1(t)) & 0x0303u) == (TIM_CCMR1_CC1S_TI1 | TIM_CCMR1_CC2S_TI2) &&
           peek(TIM_ARR(t)) == 0xFFFFu;
}

uint32_t fw_reg_read(uint32_t addr)
{
    if (addr == RCC_CR) {
        uint32_t v = peek(addr);
        if ((v & RCC_CR_HSEON) && hse_works) {
            v |= RCC_CR_HSERDY;
        }
        if ((v & RCC_CR_PLLON) && hse_works) {
            v |= RCC_CR_PLLRDY;
        }
        return v;
    }
    if (addr == RCC_CFGR) {
        uint32_t v = peek(addr);
        return (v & ~RCC_CFGR_SWS_MASK) | ((v & 3u) << 2);
    }
    if (addr == TIM_CNT(TIM5)) {
        now_us += 1.0;
        return (uint32_t)now_us;
    }
    if (addr == SPI_SR(SPI1)) {
        return peek(addr) | SPI_SR_TXE;
    }
    if (addr == SPI_DR(SPI1)) {
        *slot(SPI_SR(SPI1)) &= ~SPI_SR_RXNE;
        return peek(addr);
    }
    if (addr == USART_SR(USART1)) {
        return peek(addr) | USART_SR_TXE | USART_SR_TC;
    }
    int a = enc_axis(addr);
    if (a >= 0 && (addr & 0x3FFu) == 0x3Cu) { /* CCR3: reading clears CC3IF */
        *slot(addr - 0x3Cu + 0x10u) &= ~TIM_SR_CC3IF;
    }
    return peek(addr);
}

static void dma_maybe_run(void)
{
    uint32_t cr = peek(DMA_S7CR);
    if (!(cr & DMA_SxCR_EN)) {
        return;
    }
    if ((cr & (0x7u << 25)) != DMA_SxCR_CHSEL(4) || !(cr & DMA_SxCR_MINC) ||
        (cr & (3u << 6)) != DMA_SxCR_DIR_M2P || peek(DMA_S7PAR) != USART_DR(USART1) ||
        !(peek(USART_CR3(USART1)) & USART_CR3_DMAT)) {
        violate("DMA2 stream 7 not set up for USART1 TX");
    }
    /* the transfer, at once: M0AR is the ring's address truncated to 32 bits on this host */
    const uint8_t *base = fw_uart_ring_base();
    uint32_t off = peek(DMA_S7M0AR) - (uint32_t)(uintptr_t)base;
    uint32_t n = peek(DMA_S7NDTR);
    if (off + n > FW_TX_RING) {
        violate("DMA beyond the ring");
        return;
    }
    memcpy(wire + wire_n, base + off, n);
    wire_n += n;
    *slot(DMA_S7NDTR) = 0;
    *slot(DMA_S7CR) = cr & ~DMA_SxCR_EN;
    *slot(DMA_HISR) |= DMA_HISR_TCIF7;
}

void fw_reg_write(uint32_t addr, uint32_t value)
{
    if ((addr == GPIO_BSRR(GPIOA)) || (addr == GPIO_BSRR(GPIOB))) {
        gpio_bsrr(addr - 0x18u, value);
        return;
    }
    if (addr == SPI_DR(SPI1)) {
        adis_frame((uint16_t)value);
        return;
    }
    if (addr == DMA_HIFCR) {
        *slot(DMA_HISR) &= ~value;
        return;
    }
    if (addr == USART_DR(USART1)) {
        if (!(peek(USART_CR1(USART1)) & USART_CR1_UE)) {
            violate("USART written while disabled");
        }
        wire[wire_n++] = (uint8_t)value;
        return;
    }
    int a = enc_axis(addr);
    if (a >= 0 && (addr & 0x3FFu) == 0x10u) { /* SR: rc_w0 */
        *slot(addr) &= value;
        return;
    }
    *slot(addr) = value;
    if (addr == DMA_S7CR) {
        dma_maybe_run();
    }
}

static void encoder_move(int a, int counts)
{
    static const uint32_t tim[3] = {TIM2, TIM3, TIM4};
    if (!encoder_mode(a)) {
        return; /* a timer not in encoder mode does not count the quadrature */
    }
    enc_pos[a] += counts;
    uint32_t *cnt = slot(TIM_CNT(tim[a]));
    *cnt = (uint32_t)((int32_t)*cnt + counts) & 0xFFFFu;
}

static void encoder_index(int a)
{
    static const uint32_t tim[3] = {TIM2, TIM3, TIM4};
    uint32_t t = tim[a];
    if ((peek(TIM_CCMR2(t)) & 3u) != TIM_CCMR2_CC3S_TI3 || !(peek(TIM_CCER(t)) & TIM_CCER_CC3E)) {
        return;
    }
    uint32_t *sr = slot(TIM_SR(t));
    if (*sr & TIM_SR_CC3IF) {
        *sr |= TIM_SR_CC3OF;
    }
    *sr |= TIM_SR_CC3IF;
    *slot(TIM_CCR3(t)) = peek(TIM_CNT(t));
}

/* ---- the checks ------------------------------------------------------------------------------ */
static int passed, failed;

#define CHECK(cond, what)                                                                         \
    do {                                                                                          \
        if (cond) {                                                                               \
            passed++;                                                                             \
        } else {                                                                                  \
            failed++;                                                                             \
            printf("FAILED %s (%s:%d)%s%s\n", what, __FILE__, __LINE__,                           \
                   violations ? ": " : "", violations ? violation : "");                          \
        }                                                                                         \
    } while (0)

static void reset_model(void)
{
    nregs = 0;
    now_us = 0;
    violations = 0;
    wire_n = 0;
    cs_low = 0;
    memset(adis_regs, 0, sizeof(adis_regs));
    adis_regs[FW_ADIS_REG_PROD_ID / 2] = FW_ADIS_PROD_ID;
    adis_regs[FW_ADIS_REG_SMPL_PRD / 2] = 0x0001; /* the sensor's default: fast mode */
}

static void test_clocks(void)
{
    reset_model();
    hse_works = 1;
    CHECK(fw_clock_init() == FW_CLOCK_PLL_168MHZ, "PLL from HSE");
    uint32_t pll = peek(RCC_PLLCFGR);
    uint32_t m = pll & 0x3Fu, n = (pll >> 6) & 0x1FFu, p = 2u * (((pll >> 16) & 3u) + 1u);
    uint32_t q = (pll >> 24) & 0xFu;
    CHECK(FW_HSE_HZ / m * n / p == 168000000u, "SYSCLK = 168 MHz");
    CHECK(FW_HSE_HZ / m * n / q == 48000000u, "PLL48CK = 48 MHz");
    CHECK(FW_HSE_HZ / m >= 1000000u && FW_HSE_HZ / m <= 2000000u, "VCO input 1-2 MHz");
    CHECK(pll & RCC_PLLCFGR_SRC_HSE, "PLL source HSE");
    CHECK((peek(FLASH_ACR) & 0xFu) == 5u, "flash: 5 wait states at 168 MHz");
    CHECK((peek(RCC_CFGR) & 3u) == RCC_CFGR_SW_PLL, "SYSCLK switched to the PLL");
    CHECK(fw_pclk1_hz() == 42000000u && fw_pclk2_hz() == 84000000u, "APB1 42, APB2 84 MHz");
    CHECK(peek(PWR_CR) & PWR_CR_VOS, "voltage scale 1");
    reset_model();
    hse_works = 0;
    CHECK(fw_clock_init() == FW_CLOCK_HSI_16MHZ, "no crystal: HSI stays");
    CHECK((peek(RCC_CFGR) & 3u) == 0u && fw_sysclk_hz() == 16000000u, "HSI 16 MHz");
    hse_works = 1;
    fw_clock_init();
}

static void test_adis(void)
{
    reset_model();
    fw_clock_init();
    fw_us_clock_init();
    fw_adis_bus_init();
    CHECK(fw_adis_configure(0x000F, FW_ADIS_SENS_AVG_300DPS) == FW_ADIS_OK, "configure");
    CHECK(now_us >= FW_ADIS_STARTUP_MS * 1000.0, "waited the start-up time after reset");
    CHECK(adis_regs[FW_ADIS_REG_SMPL_PRD / 2] == 0x000F, "SMPL_PRD written (102.4 Hz)");
    CHECK(adis_regs[FW_ADIS_REG_SENS_AVG / 2] == 0x0402, "SENS_AVG: ±300 °/s, 4 taps");
    CHECK(adis_regs[FW_ADIS_REG_MSC_CTRL / 2] == 0x0006, "data ready on DIO1, active high");
    CHECK(violations == 0, "register access within SCLK and stall limits");
    uint16_t v;
    CHECK(fw_adis_read_reg(FW_ADIS_REG_PROD_ID, &v) == FW_ADIS_NORMAL_MODE,
          "no register access in normal mode (SCLK would exceed 300 kHz)");
    for (int i = 0; i < 12; i++) {
        burst_words[i] = (uint16_t)(0x8000u | (0x0100u * (unsigned)i) | (unsigned)(i * 7));
    }
    uint16_t got[12];
    double t0 = now_us;
    fw_adis_burst(got);
    CHECK(memcmp(got, burst_words, sizeof(got)) == 0, "burst: the 12 words in order");
    CHECK(violations == 0, "burst within 1 MHz, CS held low");
    CHECK(now_us - t0 < 400.0, "burst takes < 400 us (fits 819.2 Hz)");
    now_us += 1220.7; /* the next data ready, at 819.2 Hz */
    fw_adis_burst(got);
    CHECK(memcmp(got, burst_words, sizeof(got)) == 0 && violations == 0, "a second burst");
    reset_model();
    adis_regs[FW_ADIS_REG_PROD_ID / 2] = 0x0000;
    fw_us_clock_init();
    fw_adis_bus_init();
    CHECK(fw_adis_configure(1, FW_ADIS_SENS_AVG_300DPS) == FW_ADIS_NO_SENSOR, "no sensor");
}

static void test_encoders(void)
{
    reset_model();
    fw_clock_init();
    static const uint16_t start[3] = {32000, 32000, 32000};
    fw_encoders_init(start);
    uint16_t c[3];
    fw_encoders_read(c);
    CHECK(c[0] == 32000 && c[1] == 32000 && c[2] == 32000, "counters start at 32000");
    encoder_move(0, 10000); /* one turn: 2500 lines × 4 */
    encoder_move(1, -123);
    encoder_move(2, 40000); /* past the 16-bit wrap */
    fw_encoders_read(c);
    CHECK(c[0] == 42000 && c[1] == 31877 && c[2] == (uint16_t)(72000 & 0xFFFF),
          "encoder mode 3 counts, 16-bit wrap");
    fw_encoder_status_t st;
    memset(&st, 0, sizeof(st));
    encoder_index(0);
    fw_encoders_poll_index(&st);
    CHECK(st.indexed[0] && st.index_count[0] == 42000 && st.slips[0] == 0, "index captured");
    encoder_move(0, 10000);
    encoder_index(0);
    fw_encoders_poll_index(&st);
    CHECK(st.slips[0] == 0, "a turn later: no slip");
    encoder_move(0, 9990);
    encoder_index(0);
    fw_encoders_poll_index(&st);
    CHECK(st.slips[0] == 1, "10 counts missing: one slip");
    encoder_index(1);
    encoder_index(1);
    fw_encoders_poll_index(&st);
    CHECK(st.overcaptures[1] == 1, "an index missed by the polling is counted");
}

static void test_uart(void)
{
    reset_model();
    fw_clock_init();
    CHECK(fw_uart_brr(84000000u, 921600u) == 91u, "BRR 91: 923 kbaud (+0.16 %)");
    fw_uart_init(fw_pclk2_hz(), 921600u, true);
    uint8_t frame[87];
    for (int i = 0; i < 87; i++) {
        frame[i] = (uint8_t)(i * 3 + 1);
    }
    uint8_t expect[8192];
    size_t ne = 0;
    int sent = 0;
    /* queue frames faster than the ISR drains them, the ISR running now and then */
    for (int k = 0; k < 60; k++) {
        frame[0] = (uint8_t)k;
        if (fw_uart_send(frame, sizeof(frame))) {
            memcpy(expect + ne, frame, sizeof(frame));
            ne += sizeof(frame);
            sent++;
        }
        if (k % 3 == 2) {
            fw_uart_dma_isr();
        }
    }
    for (int i = 0; i < 100 && !fw_uart_idle(); i++) {
        fw_uart_dma_isr();
    }
    CHECK(fw_uart_idle(), "the ring drains");
    CHECK(sent + (int)fw_uart_dropped() == 60, "every frame sent or counted as dropped");
    CHECK(wire_n == ne && memcmp(wire, expect, ne) == 0, "DMA: the bytes in order, whole frames");
    CHECK(violations == 0, "DMA2 stream 7 channel 4, memory to USART1_DR");
    reset_model();
    fw_clock_init();
    fw_uart_init(fw_pclk2_hz(), 921600u, false);
    fw_uart_send(frame, 10);
    CHECK(wire_n == 10 && memcmp(wire, frame, 10) == 0 && violations == 0, "polled TX");
}

static void test_drdy(void)
{
    reset_model();
    fw_drdy_init();
    CHECK(((peek(SYSCFG_EXTICR1) >> 12) & 0xFu) == 0u, "EXTI3 from port A (PA3)");
    CHECK((peek(EXTI_RTSR) & (1u << 3)) && (peek(EXTI_IMR) & (1u << 3)), "rising edge, unmasked");
    CHECK(peek(NVIC_ISER(0)) & (1u << IRQ_EXTI3), "EXTI3 enabled in the NVIC");
}

int main(void)
{
    test_clocks();
    test_adis();
    test_encoders();
    test_uart();
    test_drdy();
    printf("regmodel: %d passed, %d failed\n", passed, failed);
    return failed ? 1 : 0;
}
