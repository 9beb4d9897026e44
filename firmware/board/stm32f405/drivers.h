/* The few STM32F405 peripherals the board uses, at register level (regs.h): clocks, the µs
 * clock, SPI1 to the ADIS16405 with its data-ready line, three timers as quadrature counters,
 * and USART1 with DMA. Pins and timings: docs/firmware.md. */
#ifndef FW_DRIVERS_H
#define FW_DRIVERS_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

/* ---- clocks ----------------------------------------------------------------------------- */
#define FW_HSE_HZ 8000000u /* the board's crystal; PLLM below divides it to 1 MHz */
typedef enum { FW_CLOCK_PLL_168MHZ = 0, FW_CLOCK_HSI_16MHZ = 1 } fw_clock_t;
/* HSE → PLL → 168 MHz (AHB 168, APB1 42, APB2 84 MHz; flash 5 wait states); when HSE or the
 * PLL does not start within the timeout, the HSI's 16 MHz stays (every prescaler 1). */
fw_clock_t fw_clock_init(void);
uint32_t fw_sysclk_hz(void);
uint32_t fw_pclk1_hz(void);
uint32_t fw_pclk2_hz(void);

/* ---- the µs clock (TIM5, 32 bits) and delays ---------------------------------------------- */
void fw_us_clock_init(void);
uint32_t fw_us_now(void);
void fw_delay_us(uint32_t us);

/* ---- ADIS16405 on SPI1 ---------------------------------------------------------------------
 * PA4 CS, PA5 SCLK, PA6 DOUT(MISO), PA7 DIN(MOSI); PA2 RST; PA3 ← DIO1 (data ready, EXTI3).
 * SPI mode 3, 16-bit frames, MSB first. Register access only at start-up, while the sensor is
 * in fast mode (SMPL_PRD ≤ 0x09: SCLK ≤ 2 MHz, stall ≥ 9 µs; here 328 kHz and 75 µs, the
 * normal-mode stall); bursts at ≤ 1 MHz (656 kHz), CS low for all 13 frames, no stalls. */
#define FW_ADIS_PROD_ID 0x4015u /* 16405 */
#define FW_ADIS_REG_MSC_CTRL 0x34u
#define FW_ADIS_REG_SMPL_PRD 0x36u
#define FW_ADIS_REG_SENS_AVG 0x38u
#define FW_ADIS_REG_PROD_ID 0x56u
#define FW_ADIS_BURST_CMD 0x3E00u
#define FW_ADIS_STALL_US 75u
#define FW_ADIS_STARTUP_MS 250u /* ≥ the datasheet's power-on/reset start-up time */
#define FW_ADIS_SPI_BR_REG 7u   /* fPCLK2/256 = 328 kHz at 84 MHz */
#define FW_ADIS_SPI_BR_BURST 6u /* fPCLK2/128 = 656 kHz */
#define FW_ADIS_MSC_CTRL_DRDY 0x0006u /* data ready on DIO1, active high */
#define FW_ADIS_SENS_AVG_300DPS 0x0402u /* ±300 °/s (the ingest default), 4 taps */

typedef enum {
    FW_ADIS_OK = 0,
    FW_ADIS_NO_SENSOR = 1,  /* PROD_ID was not 16405 */
    FW_ADIS_NORMAL_MODE = 2 /* register access refused: SCLK could not be ≤ 300 kHz */
} fw_adis_status_t;

void fw_adis_bus_init(void);
fw_adis_status_t fw_adis_configure(uint16_t smpl_prd, uint16_t sens_avg);
fw_adis_status_t fw_adis_write_reg(uint8_t addr, uint16_t value);
fw_adis_status_t fw_adis_read_reg(uint8_t addr, uint16_t *value);
void fw_adis_burst(uint16_t words[12]);
/* DIO1 rising edge → EXTI3 → fw_drdy_isr() (from EXTI3_IRQHandler) */
void fw_drdy_init(void);

/* ---- encoders: TIM2/TIM3/TIM4 in encoder mode 3 (×4), index on CH3 input capture --------------
 * x: TIM2 PA0/PA1 (AF1), index PB10 (TIM2_CH3, AF1); y: TIM3 PB4/PB5 (AF2), index PB0
 * (TIM3_CH3, AF2); z: TIM4 PB6/PB7 (AF2), index PB8 (TIM4_CH3, AF2). */
typedef struct {
    uint16_t index_count[3]; /* the counter latched at the last index pulse */
    uint8_t indexed[3];      /* an index pulse has been seen */
    uint32_t slips[3];       /* index pulses not a whole turn (10000 counts) from the last */
    uint32_t overcaptures[3]; /* index pulses missed by the polling (CC3OF) */
} fw_encoder_status_t;

void fw_encoders_init(const uint16_t start[3]);
void fw_encoders_read(uint16_t counts[3]);
void fw_encoders_poll_index(fw_encoder_status_t *st);

/* ---- USART1 (PA9 TX, PA10 RX; AF7), 8N1, TX by DMA2 stream 7 channel 4 or polled ------------ */
#define FW_TX_RING 2048u
void fw_uart_init(uint32_t pclk_hz, uint32_t baud, bool dma);
uint32_t fw_uart_brr(uint32_t pclk_hz, uint32_t baud);
/* Queue (DMA) or write (polled) n bytes; false, and nothing queued, when the ring cannot take
 * them all (the frame is dropped whole: its SEQ gap tells the PC). */
bool fw_uart_send(const uint8_t *data, size_t n);
/* DMA2 stream 7 interrupt: the chunk is out, start the next one. */
void fw_uart_dma_isr(void);
bool fw_uart_idle(void);
uint32_t fw_uart_dropped(void);
const uint8_t *fw_uart_ring_base(void);

/* ---- interrupts --------------------------------------------------------------------------- */
void fw_nvic_enable(int irq, uint8_t priority);
void fw_nvic_pend(int irq);

#endif
