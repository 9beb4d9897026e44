/* STM32F405 registers used by the firmware (RM0090), register by register: no vendor headers.
 * Every access goes through RD/WR, so the drivers run unchanged against the register model of
 * the host tests (FW_HOST_MODEL: firmware/host/regmodel.c). */
#ifndef FW_REGS_H
#define FW_REGS_H

#include <stdint.h>

#if defined(FW_HOST_MODEL) && FW_HOST_MODEL
uint32_t fw_reg_read(uint32_t addr);
void fw_reg_write(uint32_t addr, uint32_t value);
#define RD(a) fw_reg_read((uint32_t)(a))
#define WR(a, v) fw_reg_write((uint32_t)(a), (uint32_t)(v))
#else
#define RD(a) (*(volatile uint32_t *)(uintptr_t)(a))
#define WR(a, v) (*(volatile uint32_t *)(uintptr_t)(a) = (uint32_t)(v))
#endif
#define SETB(a, bits) WR(a, RD(a) | (uint32_t)(bits))
#define CLRB(a, bits) WR(a, RD(a) & ~(uint32_t)(bits))
#define MODIFY(a, mask, val) WR(a, (RD(a) & ~(uint32_t)(mask)) | (uint32_t)(val))

/* ---- RCC, PWR, FLASH -------------------------------------------------------------------- */
#define RCC 0x40023800u
#define RCC_CR (RCC + 0x00u)
#define RCC_PLLCFGR (RCC + 0x04u)
#define RCC_CFGR (RCC + 0x08u)
#define RCC_AHB1ENR (RCC + 0x30u)
#define RCC_APB1ENR (RCC + 0x40u)
#define RCC_APB2ENR (RCC + 0x44u)
#define RCC_CR_HSEON (1u << 16)
#define RCC_CR_HSERDY (1u << 17)
#define RCC_CR_PLLON (1u << 24)
#define RCC_CR_PLLRDY (1u << 25)
#define RCC_PLLCFGR_SRC_HSE (1u << 22)
#define RCC_CFGR_SW_PLL 0x2u
#define RCC_CFGR_SWS_MASK (0x3u << 2)
#define RCC_CFGR_SWS_PLL (0x2u << 2)
#define RCC_CFGR_PPRE1_DIV4 (0x5u << 10)
#define RCC_CFGR_PPRE2_DIV2 (0x4u << 13)
#define RCC_AHB1ENR_GPIOA (1u << 0)
#define RCC_AHB1ENR_GPIOB (1u << 1)
#define RCC_AHB1ENR_DMA2 (1u << 22)
#define RCC_APB1ENR_TIM2 (1u << 0)
#define RCC_APB1ENR_TIM3 (1u << 1)
#define RCC_APB1ENR_TIM4 (1u << 2)
#define RCC_APB1ENR_TIM5 (1u << 3)
#define RCC_APB1ENR_PWR (1u << 28)
#define RCC_APB2ENR_USART1 (1u << 4)
#define RCC_APB2ENR_SPI1 (1u << 12)
#define RCC_APB2ENR_SYSCFG (1u << 14)

#define PWR_CR 0x40007000u
#define PWR_CR_VOS (1u << 14)

#define FLASH_ACR 0x40023C00u
#define FLASH_ACR_LATENCY_5WS 5u
#define FLASH_ACR_PRFTEN (1u << 8)
#define FLASH_ACR_ICEN (1u << 9)
#define FLASH_ACR_DCEN (1u << 10)

/* ---- GPIO ------------------------------------------------------------------------------- */
#define GPIOA 0x40020000u
#define GPIOB 0x40020400u
#define GPIO_MODER(p) ((p) + 0x00u)
#define GPIO_OSPEEDR(p) ((p) + 0x08u)
#define GPIO_PUPDR(p) ((p) + 0x0Cu)
#define GPIO_IDR(p) ((p) + 0x10u)
#define GPIO_BSRR(p) ((p) + 0x18u)
#define GPIO_AFRL(p) ((p) + 0x20u)
#define GPIO_AFRH(p) ((p) + 0x24u)
#define GPIO_MODE_INPUT 0u
#define GPIO_MODE_OUTPUT 1u
#define GPIO_MODE_AF 2u

/* ---- SPI1 ------------------------------------------------------------------------------- */
#define SPI1 0x40013000u
#define SPI_CR1(s) ((s) + 0x00u)
#define SPI_SR(s) ((s) + 0x08u)
#define SPI_DR(s) ((s) + 0x0Cu)
#define SPI_CR1_CPHA (1u << 0)
#define SPI_CR1_CPOL (1u << 1)
#define SPI_CR1_MSTR (1u << 2)
#define SPI_CR1_BR_SHIFT 3
#define SPI_CR1_SPE (1u << 6)
#define SPI_CR1_SSI (1u << 8)
#define SPI_CR1_SSM (1u << 9)
#define SPI_CR1_DFF (1u << 11)
#define SPI_SR_RXNE (1u << 0)
#define SPI_SR_TXE (1u << 1)
#define SPI_SR_BSY (1u << 7)

/* ---- timers ----------------------------------------------------------------------------- */
#define TIM2 0x40000000u
#define TIM3 0x40000400u
#define TIM4 0x40000800u
#define TIM5 0x40000C00u
#define TIM_CR1(t) ((t) + 0x00u)
#define TIM_SMCR(t) ((t) + 0x08u)
#define TIM_SR(t) ((t) + 0x10u)
#define TIM_EGR(t) ((t) + 0x14u)
#define TIM_CCMR1(t) ((t) + 0x18u)
#define TIM_CCMR2(t) ((t) + 0x1Cu)
#define TIM_CCER(t) ((t) + 0x20u)
#define TIM_CNT(t) ((t) + 0x24u)
#define TIM_PSC(t) ((t) + 0x28u)
#define TIM_ARR(t) ((t) + 0x2Cu)
#define TIM_CCR3(t) ((t) + 0x3Cu)
#define TIM_CR1_CEN (1u << 0)
#define TIM_SMCR_SMS_ENCODER3 0x3u /* count on both edges of TI1 and TI2: ×4 */
#define TIM_SR_CC3IF (1u << 3)
#define TIM_SR_CC3OF (1u << 11)
#define TIM_EGR_UG (1u << 0)
#define TIM_CCMR1_CC1S_TI1 (1u << 0)
#define TIM_CCMR1_CC2S_TI2 (1u << 8)
#define TIM_CCMR1_IC1F_SHIFT 4
#define TIM_CCMR1_IC2F_SHIFT 12
#define TIM_CCMR2_CC3S_TI3 (1u << 0)
#define TIM_CCMR2_IC3F_SHIFT 4
#define TIM_CCER_CC3E (1u << 8)

/* ---- USART1 and DMA2 (stream 7, channel 4 = USART1_TX) ---------------------------------- */
#define USART1 0x40011000u
#define USART_SR(u) ((u) + 0x00u)
#define USART_DR(u) ((u) + 0x04u)
#define USART_BRR(u) ((u) + 0x08u)
#define USART_CR1(u) ((u) + 0x0Cu)
#define USART_CR3(u) ((u) + 0x14u)
#define USART_SR_TC (1u << 6)
#define USART_SR_TXE (1u << 7)
#define USART_CR1_TE (1u << 3)
#define USART_CR1_RE (1u << 2)
#define USART_CR1_UE (1u << 13)
#define USART_CR1_OVER8 (1u << 15)
#define USART_CR3_DMAT (1u << 7)

#define DMA2 0x40026400u
#define DMA_HISR (DMA2 + 0x04u)
#define DMA_HIFCR (DMA2 + 0x0Cu)
#define DMA_S7CR (DMA2 + 0x10u + 0x18u * 7u)
#define DMA_S7NDTR (DMA2 + 0x14u + 0x18u * 7u)
#define DMA_S7PAR (DMA2 + 0x18u + 0x18u * 7u)
#define DMA_S7M0AR (DMA2 + 0x1Cu + 0x18u * 7u)
#define DMA_S7FCR (DMA2 + 0x24u + 0x18u * 7u)
#define DMA_SxCR_EN (1u << 0)
#define DMA_SxCR_TCIE (1u << 4)
#define DMA_SxCR_DIR_M2P (1u << 6)
#define DMA_SxCR_MINC (1u << 10)
#define DMA_SxCR_CHSEL(c) ((uint32_t)(c) << 25)
#define DMA_HISR_TCIF7 (1u << 27)
#define DMA_HISR_ERR7 ((1u << 25) | (1u << 24) | (1u << 22)) /* TEIF7, DMEIF7, FEIF7 */
#define DMA_HIFCR_ALL7 (0x3Du << 22)

/* ---- EXTI, SYSCFG ----------------------------------------------------------------------- */
#define EXTI 0x40013C00u
#define EXTI_IMR (EXTI + 0x00u)
#define EXTI_RTSR (EXTI + 0x08u)
#define EXTI_PR (EXTI + 0x14u)
#define SYSCFG_EXTICR1 0x40013808u /* lines 0..3 */

/* ---- Cortex-M4 core --------------------------------------------------------------------- */
#define SYST_CSR 0xE000E010u
#define SYST_RVR 0xE000E014u
#define SYST_CVR 0xE000E018u
#define SYST_CSR_ENABLE (1u << 0)
#define SYST_CSR_TICKINT (1u << 1)
#define SYST_CSR_CLKSOURCE (1u << 2) /* the processor clock */
#define NVIC_ISER(n) (0xE000E100u + 4u * (n))
#define NVIC_ISPR(n) (0xE000E200u + 4u * (n))
#define NVIC_IPR_BYTE(irq) (0xE000E400u + (uint32_t)(irq))
#define SCB_CPACR 0xE000ED88u

/* interrupt numbers (RM0090 table 61) */
#define IRQ_EXTI3 9
#define IRQ_DMA2_STREAM7 70

#endif
