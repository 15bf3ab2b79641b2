/*
 * board.h - the hardware abstraction the portable main loop (board/main.c) is written against.
 *
 * A port implements these functions for one microcontroller (board/stm32f4/board_stm32f4.c is
 * the reference port: STM32F407, TIM3/TIM4 encoder mode, DAC1 + bipolar stage, GPIO switches,
 * USART1 with DMA, bxCAN1, IWDG). The firmware core (core/ecpfw.h) never calls these: main.c
 * moves data between them and the core.
 *
 * Contract, in the order main.c relies on it:
 *  - After board_init() the amplifier enable line is inactive and the DAC outputs 0 V; a reset
 *    or a hang (independent watchdog) returns to that state through hardware defaults.
 *  - board_start_tick(fn) calls fn from a timer interrupt every sample period, with a period
 *    error below 0.1 %; nothing else in the port runs at a higher interrupt priority than the
 *    tick except faults.
 *  - The byte/frame I/O functions never block.
 */
#ifndef ECP_BOARD_H
#define ECP_BOARD_H

#include <stddef.h>
#include <stdint.h>

#include "ecpfw.h"

/* Clocks, GPIO, timers, DAC, UART + DMA, CAN, independent watchdog. Amplifier disabled. */
void board_init(void);

/* Board facts for the firmware core: encoder resolution, DAC, capabilities, sample period.
 * Called after ecpfw_board_defaults(b), so a port only overrides what differs. */
void board_describe(ecpfw_board_t *b);

/* Start calling tick_fn every b->sample_period_us from the tick timer interrupt. */
void board_start_tick(void (*tick_fn)(void), uint32_t period_us);

/* Free-running microsecond clock (wraps at 2^32). */
uint32_t board_time_us(void);

/* The two 16-bit quadrature counters (cart 1, cart 2). */
void board_encoders_read(uint16_t raw[2]);

/* ECP_IN_* bits, 1 = active (polarity normalised: an open normally-closed switch is active). */
uint32_t board_inputs(void);

/* Drive the amplifier: DAC code (mid-scale = 0 V) and the enable line. When enable is 0 the
 * port writes mid-scale whatever dac_code says. */
void board_amp_write(uint16_t dac_code, int enable);

/* Serial: bytes received since the last call (DMA ring), up to cap. */
size_t board_uart_rx(uint8_t *buf, size_t cap);
/* Serial: 1 while a transmission started by board_uart_tx_start is in progress. */
int board_uart_tx_busy(void);
/* Serial: start sending n bytes by DMA; buf must stay untouched until board_uart_tx_busy() == 0. */
void board_uart_tx_start(const uint8_t *buf, size_t n);

/* CAN: pop one received standard-ID frame; returns 1 if one was available. */
int board_can_rx(uint16_t *id, uint8_t data[8], uint8_t *dlc);
/* CAN: number of free transmit mailboxes. */
int board_can_tx_free(void);
/* CAN: queue one frame in a free mailbox (frames leave in the order queued); 1 on success. */
int board_can_tx(uint16_t id, const uint8_t *data, uint8_t dlc);

/* Independent (hardware) watchdog refresh. */
void board_watchdog_kick(void);

/* Mask the tick interrupt (and everything below it) around calls into the core from the main
 * loop; returns the previous mask for board_unlock. */
uint32_t board_lock(void);
void board_unlock(uint32_t previous);

/* Unrecoverable configuration error: keep the amplifier off forever and signal it (LED). */
void board_fatal(void);

#endif /* ECP_BOARD_H */
