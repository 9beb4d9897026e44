/* Register-level drivers (drivers.h). */
#include "drivers.h"

#include "regs.h"

/* ---- clocks --------------------------------------------------------------------------------- */

#define CLOCK_TIMEOUT 200000u
#define PLL_M 8u   /* 8 MHz / 8 = 1 MHz at the VCO input */
#define PLL_N 336u /* VCO 336 MHz */
#define PLL_P 2u   /* SYSCLK 168 MHz */
#define PLL_Q 7u   /* 48 MHz for USB/SDIO */

static fw_clock_t clock_state = FW_CLOCK_HSI_16MHZ;

static bool wait_set(uint32_t addr, uint32_t mask, uint32_t value)
{
    for (uint32_t i = 0; i < CLOCK_TIMEOUT; i++) {
        if ((RD(addr) & mask) == value) {
            return true;
        }
    }
    return false;
}

fw_clock_t fw_clock_init(void)
{
    SETB(RCC_CR, RCC_CR_HSEON);
    if (!wait_set(RCC_CR, RCC_CR_HSERDY, RCC_CR_HSERDY)) {
        CLRB(RCC_CR, RCC_CR_HSEON);
        clock_state = FW_CLOCK_HSI_16MHZ;
        return clock_state;
    }
    SETB(RCC_APB1ENR, RCC_APB1ENR_PWR);
    SETB(PWR_CR, PWR_CR_VOS); /* scale 1: needed above 144 MHz */
    WR(RCC_CFGR, RCC_CFGR_PPRE1_DIV4 | RCC_CFGR_PPRE2_DIV2);
    WR(RCC_PLLCFGR, PLL_M | (PLL_N << 6) | (((PLL_P / 2u) - 1u) << 16) | RCC_PLLCFGR_SRC_HSE |
                        (PLL_Q << 24));
    SETB(RCC_CR, RCC_CR_PLLON);
    if (!wait_set(RCC_CR, RCC_CR_PLLRDY, RCC_CR_PLLRDY)) {
        WR(RCC_CFGR, 0u);
        CLRB(RCC_CR, RCC_CR_PLLON | RCC_CR_HSEON);
        clock_state = FW_CLOCK_HSI_16MHZ;
        return clock_state;
    }
    /* 5 wait states at 168 MHz and 2.7–3.6 V, with the ART accelerator */
    WR(FLASH_ACR, FLASH_ACR_LATENCY_5WS | FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN);
    MODIFY(RCC_CFGR, 0x3u, RCC_CFGR_SW_PLL);
    if (!wait_set(RCC_CFGR, RCC_CFGR_SWS_MASK, RCC_CFGR_SWS_PLL)) {
        MODIFY(RCC_CFGR, 0x3u, 0u);
        clock_state = FW_CLOCK_HSI_16MHZ;
        return clock_state;
    }
    clock_state = FW_CLOCK_PLL_168MHZ;
    return clock_state;
}

uint32_t fw_sysclk_hz(void)
{
    return clock_state == FW_CLOCK_PLL_168MHZ ? 168000000u : 16000000u;
}

uint32_t fw_pclk1_hz(void)
{
    return clock_state == FW_CLOCK_PLL_168MHZ ? 42000000u : 16000000u;
}

uint32_t fw_pclk2_hz(void)
{
    return clock_state == FW_CLOCK_PLL_168MHZ ? 84000000u : 16000000u;
}

/* ---- GPIO helpers ---------------------------------------------------------------------------- */

static void gpio_mode(uint32_t port, int pin, uint32_t mode, uint32_t af)
{
    MODIFY(GPIO_MODER(port), 0x3u << (2 * pin), mode << (2 * pin));
    MODIFY(GPIO_OSPEEDR(port), 0x3u << (2 * pin), 0x2u << (2 * pin)); /* fast */
    if (mode == GPIO_MODE_AF) {
        uint32_t reg = pin < 8 ? GPIO_AFRL(port) : GPIO_AFRH(port);
        int shift = 4 * (pin & 7);
        MODIFY(reg, 0xFu << shift, af << shift);
    }
}

static void gpio_pull(uint32_t port, int pin, uint32_t pull)
{
    MODIFY(GPIO_PUPDR(port), 0x3u << (2 * pin), pull << (2 * pin));
}

static void gpio_write(uint32_t port, int pin, bool high)
{
    WR(GPIO_BSRR(port), high ? (1u << pin) : (1u << (pin + 16)));
}

/* ---- µs clock ---------------------------------------------------------------------------------- */

void fw_us_clock_init(void)
{
    SETB(RCC_APB1ENR, RCC_APB1ENR_TIM5);
    /* the APB1 timer clock is twice PCLK1 when APB1 is divided */
    uint32_t tim_hz = fw_pclk1_hz() == fw_sysclk_hz() ? fw_pclk1_hz() : 2u * fw_pclk1_hz();
    WR(TIM_PSC(TIM5), tim_hz / 1000000u - 1u);
    WR(TIM_ARR(TIM5), 0xFFFFFFFFu);
    WR(TIM_EGR(TIM5), TIM_EGR_UG);
    WR(TIM_CR1(TIM5), TIM_CR1_CEN);
}

uint32_t fw_us_now(void)
{
    return RD(TIM_CNT(TIM5));
}

void fw_delay_us(uint32_t us)
{
    uint32_t t0 = fw_us_now();
    while (fw_us_now() - t0 < us) {
    }
}

/* ---- ADIS16405 ------------------------------------------------------------------------------------ */

#define ADIS_CS_PIN 4
#define ADIS_RST_PIN 2
#define ADIS_DRDY_PIN 3

static bool adis_normal_mode;

static void spi_speed(uint32_t br)
{
    CLRB(SPI_CR1(SPI1), SPI_CR1_SPE);
    MODIFY(SPI_CR1(SPI1), 0x7u << SPI_CR1_BR_SHIFT, br << SPI_CR1_BR_SHIFT);
    SETB(SPI_CR1(SPI1), SPI_CR1_SPE);
}

static uint16_t spi_xfer(uint16_t out)
{
    while (!(RD(SPI_SR(SPI1)) & SPI_SR_TXE)) {
    }
    WR(SPI_DR(SPI1), out);
    while (!(RD(SPI_SR(SPI1)) & SPI_SR_RXNE)) {
    }
    return (uint16_t)RD(SPI_DR(SPI1));
}

static void spi_wait_idle(void)
{
    while (RD(SPI_SR(SPI1)) & SPI_SR_BSY) {
    }
}

void fw_adis_bus_init(void)
{
    SETB(RCC_AHB1ENR, RCC_AHB1ENR_GPIOA);
    SETB(RCC_APB2ENR, RCC_APB2ENR_SPI1);
    gpio_write(GPIOA, ADIS_CS_PIN, true);
    gpio_write(GPIOA, ADIS_RST_PIN, true);
    gpio_mode(GPIOA, ADIS_CS_PIN, GPIO_MODE_OUTPUT, 0);
    gpio_mode(GPIOA, ADIS_RST_PIN, GPIO_MODE_OUTPUT, 0);
    for (int pin = 5; pin <= 7; pin++) {
        gpio_mode(GPIOA, pin, GPIO_MODE_AF, 5u);
    }
    /* mode 3 (CPOL 1, CPHA 1), master, 16-bit, software NSS */
    WR(SPI_CR1(SPI1), SPI_CR1_CPHA | SPI_CR1_CPOL | SPI_CR1_MSTR | SPI_CR1_SSM | SPI_CR1_SSI |
                          SPI_CR1_DFF | (FW_ADIS_SPI_BR_REG << SPI_CR1_BR_SHIFT));
    SETB(SPI_CR1(SPI1), SPI_CR1_SPE);
}

/* one 16-bit register frame: CS low, the frame, CS high, then the stall */
static uint16_t adis_frame(uint16_t out)
{
    gpio_write(GPIOA, ADIS_CS_PIN, false);
    uint16_t in = spi_xfer(out);
    spi_wait_idle();
    gpio_write(GPIOA, ADIS_CS_PIN, true);
    fw_delay_us(FW_ADIS_STALL_US);
    return in;
}

static void adis_write_byte(uint8_t addr, uint8_t value)
{
    /* a write sets one byte: bit 15 = 1, the address, the data */
    adis_frame((uint16_t)(0x8000u | ((uint16_t)(addr & 0x7Fu) << 8) | value));
}

fw_adis_status_t fw_adis_write_reg(uint8_t addr, uint16_t value)
{
    if (adis_normal_mode) {
        return FW_ADIS_NORMAL_MODE;
    }
    spi_speed(FW_ADIS_SPI_BR_REG);
    adis_write_byte(addr, (uint8_t)(value & 0xFFu)); /* low byte first */
    adis_write_byte((uint8_t)(addr + 1u), (uint8_t)(value >> 8));
    return FW_ADIS_OK;
}

fw_adis_status_t fw_adis_read_reg(uint8_t addr, uint16_t *value)
{
    if (adis_normal_mode) {
        return FW_ADIS_NORMAL_MODE;
    }
    spi_speed(FW_ADIS_SPI_BR_REG);
    adis_frame((uint16_t)((uint16_t)(addr & 0x7Fu) << 8)); /* the answer comes in the next one */
    *value = adis_frame(0x0000u);
    return FW_ADIS_OK;
}

fw_adis_status_t fw_adis_configure(uint16_t smpl_prd, uint16_t sens_avg)
{
    adis_normal_mode = false;
    gpio_write(GPIOA, ADIS_RST_PIN, false);
    fw_delay_us(100u);
    gpio_write(GPIOA, ADIS_RST_PIN, true);
    fw_delay_us(FW_ADIS_STARTUP_MS * 1000u);
    uint16_t id = 0;
    fw_adis_read_reg(FW_ADIS_REG_PROD_ID, &id);
    if (id != FW_ADIS_PROD_ID) {
        return FW_ADIS_NO_SENSOR;
    }
    fw_adis_write_reg(FW_ADIS_REG_MSC_CTRL, FW_ADIS_MSC_CTRL_DRDY);
    fw_adis_write_reg(FW_ADIS_REG_SENS_AVG, sens_avg);
    /* last, and its low byte only (the high byte is reserved): SMPL_PRD ≥ 0x0A puts the
     * sensor in normal mode at once, whose register SCLK limit (300 kHz) SPI1 cannot go below
     * at PCLK2 = 84 MHz — a second byte would already break it; bursts (≤ 1 MHz) still work */
    spi_speed(FW_ADIS_SPI_BR_REG);
    adis_write_byte(FW_ADIS_REG_SMPL_PRD, (uint8_t)(smpl_prd & 0x7Fu));
    adis_normal_mode = (smpl_prd & 0x7Fu) >= 0x0Au;
    return FW_ADIS_OK;
}

void fw_adis_burst(uint16_t words[12])
{
    spi_speed(FW_ADIS_SPI_BR_BURST);
    gpio_write(GPIOA, ADIS_CS_PIN, false);
    spi_xfer(FW_ADIS_BURST_CMD);
    for (int i = 0; i < 12; i++) {
        words[i] = spi_xfer(0x0000u);
    }
    spi_wait_idle();
    gpio_write(GPIOA, ADIS_CS_PIN, true);
}

void fw_drdy_init(void)
{
    SETB(RCC_APB2ENR, RCC_APB2ENR_SYSCFG);
    gpio_mode(GPIOA, ADIS_DRDY_PIN, GPIO_MODE_INPUT, 0);
    gpio_pull(GPIOA, ADIS_DRDY_PIN, 2u); /* pull-down: no sensor, no interrupts */
    MODIFY(SYSCFG_EXTICR1, 0xFu << (4 * ADIS_DRDY_PIN), 0u << (4 * ADIS_DRDY_PIN)); /* PA3 */
    SETB(EXTI_RTSR, 1u << ADIS_DRDY_PIN);
    SETB(EXTI_IMR, 1u << ADIS_DRDY_PIN);
    fw_nvic_enable(IRQ_EXTI3, 0x20u);
}

/* ---- encoders ---------------------------------------------------------------------------------------- */

static const uint32_t ENC_TIM[3] = {TIM2, TIM3, TIM4};

void fw_encoders_init(const uint16_t start[3])
{
    SETB(RCC_AHB1ENR, RCC_AHB1ENR_GPIOA | RCC_AHB1ENR_GPIOB);
    SETB(RCC_APB1ENR, RCC_APB1ENR_TIM2 | RCC_APB1ENR_TIM3 | RCC_APB1ENR_TIM4);
    gpio_mode(GPIOA, 0, GPIO_MODE_AF, 1u);  /* TIM2_CH1 */
    gpio_mode(GPIOA, 1, GPIO_MODE_AF, 1u);  /* TIM2_CH2 */
    gpio_mode(GPIOB, 10, GPIO_MODE_AF, 1u); /* TIM2_CH3: index */
    gpio_mode(GPIOB, 4, GPIO_MODE_AF, 2u);  /* TIM3_CH1 */
    gpio_mode(GPIOB, 5, GPIO_MODE_AF, 2u);  /* TIM3_CH2 */
    gpio_mode(GPIOB, 0, GPIO_MODE_AF, 2u);  /* TIM3_CH3: index */
    gpio_mode(GPIOB, 6, GPIO_MODE_AF, 2u);  /* TIM4_CH1 */
    gpio_mode(GPIOB, 7, GPIO_MODE_AF, 2u);  /* TIM4_CH2 */
    gpio_mode(GPIOB, 8, GPIO_MODE_AF, 2u);  /* TIM4_CH3: index */
    for (int a = 0; a < 3; a++) {
        uint32_t t = ENC_TIM[a];
        WR(TIM_CR1(t), 0u);
        /* TI1, TI2 on their inputs with a 4-sample digital filter (fCK_INT/1, N = 4) */
        WR(TIM_CCMR1(t), TIM_CCMR1_CC1S_TI1 | TIM_CCMR1_CC2S_TI2 | (0x2u << TIM_CCMR1_IC1F_SHIFT) |
                             (0x2u << TIM_CCMR1_IC2F_SHIFT));
        WR(TIM_CCMR2(t), TIM_CCMR2_CC3S_TI3 | (0x2u << TIM_CCMR2_IC3F_SHIFT));
        WR(TIM_CCER(t), TIM_CCER_CC3E); /* CC1/CC2 rising polarity; CH3 captures on its edge */
        WR(TIM_SMCR(t), TIM_SMCR_SMS_ENCODER3);
        WR(TIM_ARR(t), 0xFFFFu); /* 16-bit counters on the wire, TIM2's too */
        WR(TIM_CNT(t), start[a]);
        WR(TIM_SR(t), 0u);
        WR(TIM_CR1(t), TIM_CR1_CEN);
    }
}

void fw_encoders_read(uint16_t counts[3])
{
    for (int a = 0; a < 3; a++) {
        counts[a] = (uint16_t)RD(TIM_CNT(ENC_TIM[a]));
    }
}

void fw_encoders_poll_index(fw_encoder_status_t *st)
{
    for (int a = 0; a < 3; a++) {
        uint32_t t = ENC_TIM[a];
        uint32_t sr = RD(TIM_SR(t));
        if (!(sr & TIM_SR_CC3IF)) {
            continue;
        }
        uint16_t c = (uint16_t)RD(TIM_CCR3(t)); /* reading CCR3 clears CC3IF */
        if (sr & TIM_SR_CC3OF) {
            st->overcaptures[a]++;
            WR(TIM_SR(t), ~TIM_SR_CC3OF); /* rc_w0 */
        }
        if (st->indexed[a]) {
            /* one index pulse per turn: the previous one a whole turn away, or the same
             * position passed again the other way (the pulse is one quadrature cycle wide, so
             * its edge lands up to 4 counts apart with the direction) */
            int32_t d = (int16_t)(uint16_t)(c - st->index_count[a]);
            int32_t off = d < -5000 ? d + 10000 : (d > 5000 ? d - 10000 : d);
            if (off > 4 || off < -4) {
                st->slips[a]++;
            }
        }
        st->indexed[a] = 1u;
        st->index_count[a] = c;
    }
}

/* ---- USART1 with DMA2 stream 7 --------------------------------------------------------------------- */

static uint8_t tx_ring[FW_TX_RING];
static volatile uint32_t tx_head, tx_tail, tx_busy_len; /* tail … head queued */
static uint32_t tx_dropped;
static bool tx_dma;

uint32_t fw_uart_brr(uint32_t pclk_hz, uint32_t baud)
{
    /* OVER8 = 0: BRR = USARTDIV·16 = f/baud, mantissa and 4-bit fraction in one number */
    return (pclk_hz + baud / 2u) / baud;
}

void fw_uart_init(uint32_t pclk_hz, uint32_t baud, bool dma)
{
    SETB(RCC_AHB1ENR, RCC_AHB1ENR_GPIOA);
    SETB(RCC_APB2ENR, RCC_APB2ENR_USART1);
    gpio_mode(GPIOA, 9, GPIO_MODE_AF, 7u);
    gpio_mode(GPIOA, 10, GPIO_MODE_AF, 7u);
    WR(USART_CR1(USART1), 0u);
    WR(USART_BRR(USART1), fw_uart_brr(pclk_hz, baud));
    tx_dma = dma;
    tx_head = tx_tail = tx_busy_len = 0u;
    if (dma) {
        SETB(RCC_AHB1ENR, RCC_AHB1ENR_DMA2);
        WR(DMA_S7CR, 0u);
        WR(DMA_HIFCR, DMA_HIFCR_ALL7);
        WR(DMA_S7PAR, USART_DR(USART1));
        WR(DMA_S7FCR, 0u); /* direct mode */
        WR(USART_CR3(USART1), USART_CR3_DMAT);
        fw_nvic_enable(IRQ_DMA2_STREAM7, 0x40u);
    }
    WR(USART_CR1(USART1), USART_CR1_UE | USART_CR1_TE | USART_CR1_RE);
}

static void dma_start(void)
{
    /* the contiguous run from the tail: up to the head, or to the ring's end */
    uint32_t tail = tx_tail, head = tx_head;
    if (tx_busy_len != 0u || tail == head) {
        return;
    }
    uint32_t t = tail % FW_TX_RING, h = head % FW_TX_RING;
    uint32_t n = (h > t) ? h - t : FW_TX_RING - t;
    if (n > head - tail) {
        n = head - tail;
    }
    tx_busy_len = n;
    WR(DMA_S7M0AR, (uint32_t)(uintptr_t)&tx_ring[t]);
    WR(DMA_S7NDTR, n);
    WR(DMA_S7CR, DMA_SxCR_CHSEL(4) | DMA_SxCR_MINC | DMA_SxCR_DIR_M2P | DMA_SxCR_TCIE);
    WR(USART_SR(USART1), ~USART_SR_TC); /* TC is rc_w0 */
    SETB(DMA_S7CR, DMA_SxCR_EN);
}

bool fw_uart_send(const uint8_t *data, size_t n)
{
    if (!tx_dma) {
        for (size_t i = 0; i < n; i++) {
            while (!(RD(USART_SR(USART1)) & USART_SR_TXE)) {
            }
            WR(USART_DR(USART1), data[i]);
        }
        return true;
    }
    uint32_t head = tx_head;
    if (n > FW_TX_RING - (head - tx_tail)) {
        tx_dropped++;
        return false;
    }
    for (size_t i = 0; i < n; i++) {
        tx_ring[(head + i) % FW_TX_RING] = data[i];
    }
    tx_head = head + (uint32_t)n;
    dma_start();
    return true;
}

void fw_uart_dma_isr(void)
{
    uint32_t isr = RD(DMA_HISR);
    WR(DMA_HIFCR, DMA_HIFCR_ALL7);
    if (!(isr & (DMA_HISR_TCIF7 | DMA_HISR_ERR7))) {
        return;
    }
    /* on an error the chunk counts as sent too: the stream resynchronises on the next frame */
    tx_tail += tx_busy_len;
    tx_busy_len = 0u;
    dma_start();
}

bool fw_uart_idle(void)
{
    return tx_head == tx_tail;
}

uint32_t fw_uart_dropped(void)
{
    return tx_dropped;
}

const uint8_t *fw_uart_ring_base(void)
{
    return tx_ring;
}

/* ---- NVIC ---------------------------------------------------------------------------------------------- */

void fw_nvic_enable(int irq, uint8_t priority)
{
    uint32_t word = 0xE000E400u + 4u * ((uint32_t)irq / 4u);
    int shift = 8 * (irq % 4);
    MODIFY(word, 0xFFu << shift, (uint32_t)priority << shift);
    WR(NVIC_ISER((uint32_t)irq / 32u), 1u << (irq % 32));
}

void fw_nvic_pend(int irq)
{
    WR(NVIC_ISPR((uint32_t)irq / 32u), 1u << (irq % 32));
}
