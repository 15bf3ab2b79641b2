/*
 * main.c - portable firmware main loop: hardware (board.h) <-> firmware core (core/ecpfw.h).
 *
 * Two execution contexts:
 *  - the tick interrupt (app_tick, every sample period): read encoders and inputs, run
 *    ecpfw_tick, write the amplifier, start the UART DMA with whatever the core queued, hand
 *    CAN frames to free mailboxes, refresh the hardware watchdog if the main loop is alive;
 *  - the main loop: move received serial bytes and CAN frames into the core, with the tick
 *    interrupt masked (board_lock), and apply an ESTOP to the amplifier at once.
 * The core is therefore never entered concurrently. Its context is this file's one object.
 *
 * The hardware watchdog is refreshed by the tick only if the main loop has run since the last
 * tick: a stuck main loop stops command reception (the core's command watchdog then zeroes the
 * force) and a stuck tick stops the refresh (the MCU resets with the amplifier disabled).
 */
#include <stddef.h>
#include <stdint.h>

#include "board.h"
#include "ecpfw.h"

#define UART_TX_CHUNK 192u /* bytes per DMA transfer: < 1 ms at 2 Mbaud (10 bits per byte) */
#define UART_RX_CHUNK 64u

typedef struct {
    ecpfw_ctx_t core;
    uint8_t tx_dma[UART_TX_CHUNK]; /* owned by the DMA while board_uart_tx_busy() */
    volatile uint8_t main_alive;
} app_t;

static app_t app;

static void apply_outputs(void)
{
    board_amp_write(ecpfw_dac_code(&app.core), ecpfw_amp_enabled(&app.core));
}

static void app_tick(void)
{
    uint16_t raw[2];
    uint16_t id;
    uint8_t data[8];
    uint8_t dlc;

    board_encoders_read(raw);
    ecpfw_tick(&app.core, board_time_us(), raw, board_inputs());
    apply_outputs();

    if (!board_uart_tx_busy()) {
        size_t n = ecpfw_tx(&app.core, app.tx_dma, sizeof app.tx_dma);
        if (n > 0u) {
            board_uart_tx_start(app.tx_dma, n);
        }
    }
    /* only pop a frame from the core when a mailbox can take it */
    while (board_can_tx_free() > 0 && ecpfw_tx_can(&app.core, &id, data, &dlc)) {
        (void)board_can_tx(id, data, dlc);
    }

    if (app.main_alive) {
        app.main_alive = 0;
        board_watchdog_kick();
    }
}

int main(void)
{
    ecpfw_board_t desc;
    uint8_t rx[UART_RX_CHUNK];

    board_init();
    ecpfw_board_defaults(&desc);
    board_describe(&desc);
    if (ecpfw_init(&app.core, &desc) != 0) {
        board_fatal(); /* does not return; the amplifier stays disabled */
    }
    apply_outputs();
    app.main_alive = 1;
    board_start_tick(app_tick, desc.sample_period_us);

    for (;;) {
        size_t n = board_uart_rx(rx, sizeof rx);
        uint16_t id;
        uint8_t data[8];
        uint8_t dlc;
        if (n > 0u) {
            uint32_t m = board_lock();
            (void)ecpfw_rx_bytes(&app.core, rx, n);
            if (!ecpfw_amp_enabled(&app.core)) {
                apply_outputs(); /* an ESTOP acts now, not at the next tick */
            }
            board_unlock(m);
        }
        while (board_can_rx(&id, data, &dlc)) {
            uint32_t m = board_lock();
            (void)ecpfw_rx_can(&app.core, id, data, dlc);
            if (!ecpfw_amp_enabled(&app.core)) {
                apply_outputs();
            }
            board_unlock(m);
        }
        app.main_alive = 1;
    }
}
