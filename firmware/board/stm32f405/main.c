/* The board's sample loop: at each data-ready (the ADIS16405's DIO1, or — SENSOR=emulated — the
 * SysTick at the profile's rate), read the burst and the encoders, send the IMU and encoder
 * frames, run the filter on the sample, send its estimate (docs/firmware.md). */
#include <stdbool.h>
#include <stdint.h>

#include "../../core/adis16405.h"
#include "../../core/filter.h"
#include "../../core/profile.h"
#include "../../core/protocol.h"
#include "drivers.h"
#include "regs.h"

#ifndef FW_SENSOR_EMULATED
#define FW_SENSOR_EMULATED 0
#endif
#ifndef FW_FILTER
#define FW_FILTER FW_FILTER_EKF_DCM_EXT
#endif
#ifndef FW_RATE_MHZ
#define FW_RATE_MHZ 100000u
#endif
#ifndef FW_SMPL_PRD
#define FW_SMPL_PRD 15
#endif
#ifndef FW_BAUD
#define FW_BAUD 921600u
#endif
#ifndef FW_SCENARIO
#define FW_SCENARIO 4
#endif
#ifndef FW_TX_DMA
#define FW_TX_DMA 1
#endif
#ifndef FW_BENCH
#define FW_BENCH 0
#endif
#define FW_ENC_START 32000u /* power-up: the table at its zero, every axis */

/* What QEMU's loader (or a debugger) may place in RAM before the start (SENSOR=emulated):
 * `-device loader,addr=0x2001FF00,data=0x54524958,data-len=4` and the fields after it. */
#define FW_BOOT_MAGIC 0x54524958u /* "TRIX" */
typedef struct {
    uint32_t magic;
    uint32_t scenario;
    uint32_t seed;
    uint32_t rate_mhz;
    uint32_t duration_s;
} fw_boot_config_t;
__attribute__((section(".noinit"))) volatile fw_boot_config_t fw_boot_config;

static volatile uint32_t drdy_events; /* data-ready edges (or emulated ticks) */
static volatile uint32_t drdy_t_us;   /* the µs clock at the latest one */
static fw_filter_t filter;
static fw_writer_t writer;

void EXTI3_IRQHandler(void);
void SysTick_Handler(void);
void DMA2_Stream7_IRQHandler(void);
int main(void);

void EXTI3_IRQHandler(void)
{
    WR(EXTI_PR, 1u << 3);
#if !FW_SENSOR_EMULATED
    drdy_t_us = fw_us_now();
#endif
    drdy_events++;
}

void SysTick_Handler(void)
{
#if FW_SENSOR_EMULATED && !FW_BENCH
    /* QEMU drives no GPIO, so the emulated data-ready is a software-pended EXTI3: the loop
     * runs the interrupt path of the real board */
    fw_nvic_pend(IRQ_EXTI3);
#endif
}

void DMA2_Stream7_IRQHandler(void)
{
    fw_uart_dma_isr();
}

static void wait_for_interrupt(void)
{
    __asm__ volatile("wfi");
}

static void send_sample(uint32_t t_us, const uint16_t words[12], const uint16_t counts[3],
                        float dt)
{
    uint8_t buf[FW_IMU_FRAME_BYTES + FW_ENCODER_FRAME_BYTES + FW_BOARD_ATTITUDE_FRAME_BYTES];
    uint16_t imu_seq = writer.next_seq[FW_TYPE_IMU];
    size_t n = fw_frame_imu(&writer, buf, t_us, words);
    n += fw_frame_encoder(&writer, buf + n, t_us, counts);
    fw_uart_send(buf, n); /* the sensor data first: the filter's time is not its latency */
    float gyr[3], acc[3], mag[3];
    fw_adis_decode(words, gyr, acc, mag);
    uint32_t flags = fw_filter_update(&filter, gyr, acc, mag, true, dt);
    n = fw_frame_board_attitude(&writer, buf, t_us, imu_seq, (uint16_t)flags, (uint8_t)FW_FILTER,
                                fw_filter_quat(&filter));
    fw_uart_send(buf, n);
}

#if FW_SENSOR_EMULATED
static fw_profile_t profile;

static void boot_settings(int *scenario, uint32_t *seed, uint32_t *rate_mhz, float *duration_s)
{
    *scenario = FW_SCENARIO;
    *seed = 1u;
    *rate_mhz = FW_RATE_MHZ;
    *duration_s = 3600.0f;
    if (fw_boot_config.magic == FW_BOOT_MAGIC) {
        *scenario = (int)fw_boot_config.scenario;
        *seed = fw_boot_config.seed;
        if (fw_boot_config.rate_mhz != 0u) {
            *rate_mhz = fw_boot_config.rate_mhz;
        }
        if (fw_boot_config.duration_s != 0u) {
            *duration_s = (float)fw_boot_config.duration_s;
        }
    }
}

/* QEMU's netduinoplus2 runs the core at 168 MHz whatever RCC (not emulated) says, and so does
 * the board once its PLL is up: the profile's rate is taken against that */
#define FW_EMULATED_CORE_HZ 168000000u

static void systick_at(uint32_t rate_mhz)
{
    uint64_t reload = ((uint64_t)FW_EMULATED_CORE_HZ * 1000u + rate_mhz / 2u) / rate_mhz;
    WR(SYST_RVR, (uint32_t)reload - 1u);
    WR(SYST_CVR, 0u);
    WR(SYST_CSR, SYST_CSR_ENABLE | SYST_CSR_TICKINT | SYST_CSR_CLKSOURCE);
}
#endif

#if FW_BENCH
/* make cost: every filter's update timed by the SysTick over the profile, printed as text (with
 * QEMU's -icount shift=0 one instruction is one ns of emulated time, so the ticks count
 * instructions: tools/cost.py) */
static void put_text(const char *s)
{
    const char *e = s;
    while (*e) {
        e++;
    }
    fw_uart_send((const uint8_t *)s, (size_t)(e - s));
}

static void put_u32(uint32_t v)
{
    char d[11];
    int i = 10;
    d[i] = '\0';
    do {
        d[--i] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v);
    put_text(&d[i]);
}

static uint32_t ticks_between(uint32_t a, uint32_t b)
{
    return (a - b) & 0x00FFFFFFu; /* the SysTick counts down */
}

static void bench(void)
{
    static const fw_filter_kind_t kinds[2] = {FW_FILTER_ESKF, FW_FILTER_EKF_DCM_EXT};
    WR(SYST_RVR, 0x00FFFFFFu);
    WR(SYST_CVR, 0u);
    WR(SYST_CSR, SYST_CSR_ENABLE | SYST_CSR_CLKSOURCE);
    uint32_t a = RD(SYST_CVR), b = RD(SYST_CVR);
    uint32_t overhead = ticks_between(a, b);
    put_text("bench clock sysclk_hz ");
    put_u32(fw_sysclk_hz());
    put_text(" overhead_ticks ");
    put_u32(overhead);
    put_text("\n");
    for (int f = 0; f < 2; f++) {
        fw_profile_init(&profile, FW_SCENARIO, FW_RATE_MHZ, 60.0f, 1u, true);
        fw_filter_reset(&filter, kinds[f]);
        uint64_t sum = 0;
        uint32_t n = 0, max = 0;
        for (uint32_t k = 0; k < 3000u; k++) {
            fw_profile_sample_t s;
            fw_profile_sample(&profile, k, &s);
            float gyr[3], acc[3], mag[3];
            fw_adis_decode(s.words, gyr, acc, mag);
            uint32_t t0 = RD(SYST_CVR);
            uint32_t flags = fw_filter_update(&filter, gyr, acc, mag, true, 0.01f);
            uint32_t t = ticks_between(t0, RD(SYST_CVR)) - overhead;
            if (!(flags & FW_F_CALIBRATING) && k >= 1000u) { /* running, past the rest */
                sum += t;
                n++;
                max = t > max ? t : max;
            }
        }
        put_text("bench ");
        put_text(fw_filter_name(kinds[f]));
        put_text(" updates ");
        put_u32(n);
        put_text(" mean_ticks ");
        put_u32((uint32_t)(sum / (n ? n : 1u)));
        put_text(" max_ticks ");
        put_u32(max);
        put_text("\n");
    }
    put_text("bench done\n");
}
#endif

int main(void)
{
    fw_clock_init();
    fw_uart_init(fw_pclk2_hz(), FW_BAUD, FW_TX_DMA);
    fw_filter_reset(&filter, FW_FILTER);
#if FW_BENCH
    bench();
    for (;;) {
        wait_for_interrupt();
    }
#elif FW_SENSOR_EMULATED
    int scenario;
    uint32_t seed, rate_mhz;
    float duration_s;
    boot_settings(&scenario, &seed, &rate_mhz, &duration_s);
    if (!fw_profile_init(&profile, scenario, rate_mhz, duration_s, seed, true)) {
        fw_profile_init(&profile, FW_SCENARIO, FW_RATE_MHZ, duration_s, seed, true);
        rate_mhz = FW_RATE_MHZ;
    }
    fw_nvic_enable(IRQ_EXTI3, 0x20u);
    systick_at(rate_mhz);
    uint32_t k = 0, last_t = 0;
    float dt0 = 1000.0f / (float)rate_mhz;
    for (;;) {
        while (drdy_events == k) {
            wait_for_interrupt();
        }
        /* every tick is a sample: ticks that came while the loop was busy (QEMU catching up
         * after the host held it back) are served at once, so the profile's time has no gaps */
        while (k != drdy_events) {
            fw_profile_sample_t s;
            fw_profile_sample(&profile, k, &s);
            float dt = k == 0 ? dt0 : (float)(s.t_us - last_t) * 1e-6f;
            last_t = s.t_us;
            send_sample(s.t_us, s.words, s.counts, dt);
            k++;
        }
    }
#else
    static fw_encoder_status_t enc_status;
    fw_us_clock_init();
    fw_adis_bus_init();
    while (fw_adis_configure(FW_SMPL_PRD, FW_ADIS_SENS_AVG_300DPS) == FW_ADIS_NO_SENSOR) {
        fw_delay_us(1000000u); /* no sensor (yet): try again every second */
    }
    static const uint16_t start[3] = {FW_ENC_START, FW_ENC_START, FW_ENC_START};
    fw_encoders_init(start);
    fw_drdy_init();
    static uint32_t overruns; /* data-ready edges the loop was too late for */
    uint32_t seen = drdy_events, last_t = 0;
    bool first = true;
    float dt0 = (float)(FW_SMPL_PRD + 1) / 1638.4f;
    for (;;) {
        while (drdy_events == seen) {
            wait_for_interrupt();
        }
        uint32_t events = drdy_events, t_us = drdy_t_us;
        overruns += events - seen - 1u;
        seen = events;
        uint16_t words[12], counts[3];
        fw_adis_burst(words);
        fw_encoders_read(counts);
        fw_encoders_poll_index(&enc_status);
        float dt = first ? dt0 : (float)(t_us - last_t) * 1e-6f;
        first = false;
        last_t = t_us;
        send_sample(t_us, words, counts, dt);
    }
#endif
}
