/*
 * board_stm32f4.c - reference port of board.h for an STM32F407 (168 MHz Cortex-M4F).
 *
 * Built by `make stm32` (arm-none-eabi-gcc -std=c99 -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16
 * -mfloat-abi=hard) with startup_stm32f407.c and stm32f407vg.ld into build/stm32f4/ecp210_fw.elf;
 * `make stm32-check` verifies the image. Register names are CMSIS, from stm32f407_regs.h (a
 * checked subset of ST's stm32f407xx.h), so the file also builds against the vendor headers.
 * Compiled and link-checked only: not yet run on silicon.
 *
 * Clocks: HSE 8 MHz -> PLL (M 8, N 336, P 2) -> SYSCLK 168 MHz; AHB 168, APB1 42 (timers 84),
 * APB2 84 MHz. Flash 5 wait states.
 *
 * Pins and peripherals
 *   cart 1 encoder   TIM3 CH1/CH2 = PA6/PA7 (AF2), encoder mode 3 (x4), 16-bit counter
 *   cart 2 encoder   TIM4 CH1/CH2 = PB6/PB7 (AF2), same
 *   time base        TIM2, 32-bit, 1 MHz free-running -> board_time_us()
 *   sample tick      TIM6 update interrupt, 1 kHz (priority 1)
 *   amplifier cmd    DAC1 OUT1 = PA4, 12 bit, buffered; external bipolar stage
 *                    V_amp = (V_dac - 1.65 V) * 6.06 -> code 2048 = 0 V, 0 / 4095 = -/+10 V
 *   amplifier enable PB0 push-pull, high = enabled; external 10 k pull-down, so reset = off
 *   amplifier fault  PB1 input, pull-up, low = fault
 *   limit switches   PC0 LSW1_NEG, PC1 LSW1_POS, PC2 LSW2_NEG, PC3 LSW2_POS: normally-closed
 *                    to GND, pull-ups: closed = 0 = inactive, open (pressed or cut) = 1 = active
 *   e-stop button    PC4, normally-closed to GND, same polarity
 *   host serial      USART1 TX/RX = PA9/PA10 (AF7), 2 000 000 baud 8N1 (BRR exact at 84 MHz),
 *                    RX: DMA2 Stream2 Ch4 circular 256 B, TX: DMA2 Stream7 Ch4 normal
 *   CAN              CAN1 RX/TX = PB8/PB9 (AF9), 1 Mbit/s: prescaler 3, BS1 11, BS2 2, SJW 1
 *                    (14 tq, sample point 85.7 %); TX in chronological order (TXFP), automatic
 *                    bus-off recovery; one accept-all filter into FIFO0 (the core filters IDs)
 *   hardware wdog    IWDG, LSI 32 kHz / 4, reload 80 -> 10 ms
 *   status LED       PD12
 */
#include "board.h"

#include "stm32f407_regs.h"

#define RX_RING 256u

/* Port-private hardware state (DMA ring position, tick callback). The core's state is not here:
 * it lives in the application's ecpfw_ctx_t. */
static volatile uint8_t uart_rx_ring[RX_RING];
static uint32_t uart_rx_pos;
static void (*tick_handler)(void);

static void gpio_af(GPIO_TypeDef *port, uint32_t pin, uint32_t af)
{
    port->MODER = (port->MODER & ~(3u << (2u * pin))) | (2u << (2u * pin));
    port->OSPEEDR |= 3u << (2u * pin);
    if (pin < 8u) {
        port->AFR[0] = (port->AFR[0] & ~(0xFu << (4u * pin))) | (af << (4u * pin));
    } else {
        port->AFR[1] = (port->AFR[1] & ~(0xFu << (4u * (pin - 8u)))) | (af << (4u * (pin - 8u)));
    }
}

static void gpio_input_pullup(GPIO_TypeDef *port, uint32_t pin)
{
    port->MODER &= ~(3u << (2u * pin));
    port->PUPDR = (port->PUPDR & ~(3u << (2u * pin))) | (1u << (2u * pin));
}

static void gpio_output(GPIO_TypeDef *port, uint32_t pin)
{
    port->BSRR = 1u << (pin + 16u); /* low first */
    port->MODER = (port->MODER & ~(3u << (2u * pin))) | (1u << (2u * pin));
}

static void clocks_init(void)
{
    RCC->CR |= RCC_CR_HSEON;
    while ((RCC->CR & RCC_CR_HSERDY) == 0u) {
    }
    RCC->APB1ENR |= RCC_APB1ENR_PWREN;
    PWR->CR |= PWR_CR_VOS;
    FLASH->ACR = FLASH_ACR_LATENCY_5WS | FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN;
    RCC->CFGR = RCC_CFGR_HPRE_DIV1 | RCC_CFGR_PPRE1_DIV4 | RCC_CFGR_PPRE2_DIV2;
    RCC->PLLCFGR = (8u << RCC_PLLCFGR_PLLM_Pos) | (336u << RCC_PLLCFGR_PLLN_Pos) | (0u << RCC_PLLCFGR_PLLP_Pos) |
                   RCC_PLLCFGR_PLLSRC_HSE | (7u << RCC_PLLCFGR_PLLQ_Pos);
    RCC->CR |= RCC_CR_PLLON;
    while ((RCC->CR & RCC_CR_PLLRDY) == 0u) {
    }
    RCC->CFGR |= RCC_CFGR_SW_PLL;
    while ((RCC->CFGR & RCC_CFGR_SWS) != RCC_CFGR_SWS_PLL) {
    }
}

static void encoder_init(TIM_TypeDef *tim)
{
    tim->CR1 = 0;
    tim->ARR = 0xFFFFu;
    tim->CCMR1 = TIM_CCMR1_CC1S_0 | TIM_CCMR1_CC2S_0 /* TI1, TI2 */
                 | (3u << TIM_CCMR1_IC1F_Pos) | (3u << TIM_CCMR1_IC2F_Pos); /* 8-sample filter */
    tim->CCER = 0; /* set TIM_CCER_CC2P here if a cart counts the wrong way */
    tim->SMCR = TIM_SMCR_SMS_0 | TIM_SMCR_SMS_1; /* encoder mode 3: both edges of both inputs */
    tim->CNT = 0;
    tim->CR1 = TIM_CR1_CEN;
}

void board_init(void)
{
    clocks_init();
    RCC->AHB1ENR |= RCC_AHB1ENR_GPIOAEN | RCC_AHB1ENR_GPIOBEN | RCC_AHB1ENR_GPIOCEN | RCC_AHB1ENR_GPIODEN |
                    RCC_AHB1ENR_DMA2EN;
    RCC->APB1ENR |= RCC_APB1ENR_TIM2EN | RCC_APB1ENR_TIM3EN | RCC_APB1ENR_TIM4EN | RCC_APB1ENR_TIM6EN |
                    RCC_APB1ENR_DACEN | RCC_APB1ENR_CAN1EN;
    RCC->APB2ENR |= RCC_APB2ENR_USART1EN;

    /* amplifier first: enable low, DAC at mid-scale */
    gpio_output(GPIOB, 0u);
    gpio_input_pullup(GPIOB, 1u);
    GPIOA->MODER |= 3u << (2u * 4u); /* PA4 analog */
    DAC->DHR12R1 = 2048u;
    DAC->CR = DAC_CR_EN1;

    /* inputs and LED */
    gpio_input_pullup(GPIOC, 0u);
    gpio_input_pullup(GPIOC, 1u);
    gpio_input_pullup(GPIOC, 2u);
    gpio_input_pullup(GPIOC, 3u);
    gpio_input_pullup(GPIOC, 4u);
    gpio_output(GPIOD, 12u);

    /* encoders */
    gpio_af(GPIOA, 6u, 2u);
    gpio_af(GPIOA, 7u, 2u);
    gpio_af(GPIOB, 6u, 2u);
    gpio_af(GPIOB, 7u, 2u);
    encoder_init(TIM3);
    encoder_init(TIM4);

    /* 1 MHz time base */
    TIM2->PSC = 84u - 1u;
    TIM2->ARR = 0xFFFFFFFFu;
    TIM2->EGR = TIM_EGR_UG;
    TIM2->CR1 = TIM_CR1_CEN;

    /* USART1 + DMA2: RX stream 2 circular, TX stream 7 */
    gpio_af(GPIOA, 9u, 7u);
    gpio_af(GPIOA, 10u, 7u);
    USART1->BRR = (2u << 4) | 10u; /* 84 MHz / (16 * 2.625) = 2 000 000 baud */
    USART1->CR3 = USART_CR3_DMAR | USART_CR3_DMAT;
    DMA2_Stream2->CR = 0;
    DMA2_Stream2->PAR = (uint32_t)&USART1->DR;
    DMA2_Stream2->M0AR = (uint32_t)uart_rx_ring;
    DMA2_Stream2->NDTR = RX_RING;
    DMA2_Stream2->CR = (4u << DMA_SxCR_CHSEL_Pos) | DMA_SxCR_MINC | DMA_SxCR_CIRC | DMA_SxCR_EN;
    DMA2_Stream7->CR = 0;
    DMA2_Stream7->PAR = (uint32_t)&USART1->DR;
    USART1->CR1 = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE;
    uart_rx_pos = 0;

    /* CAN1 at 1 Mbit/s */
    gpio_af(GPIOB, 8u, 9u);
    gpio_af(GPIOB, 9u, 9u);
    CAN1->MCR = CAN_MCR_INRQ;
    while ((CAN1->MSR & CAN_MSR_INAK) == 0u) {
    }
    CAN1->MCR = CAN_MCR_INRQ | CAN_MCR_ABOM | CAN_MCR_TXFP;
    CAN1->BTR = (0u << CAN_BTR_SJW_Pos) | (1u << CAN_BTR_TS2_Pos) | (10u << CAN_BTR_TS1_Pos) | (2u << CAN_BTR_BRP_Pos);
    CAN1->FMR |= CAN_FMR_FINIT;
    CAN1->FA1R &= ~1u;
    CAN1->FS1R |= 1u;  /* filter 0: 32-bit */
    CAN1->FM1R &= ~1u; /* mask mode */
    CAN1->sFilterRegister[0].FR1 = 0u;
    CAN1->sFilterRegister[0].FR2 = 0u; /* mask 0: accept everything */
    CAN1->FFA1R &= ~1u;                /* FIFO0 */
    CAN1->FA1R |= 1u;
    CAN1->FMR &= ~CAN_FMR_FINIT;
    /* Normal mode follows by itself after 11 recessive bits. Not waited for: a missing
     * transceiver or a stuck bus must not hold up the boot (serial still works, the IWDG starts). */
    CAN1->MCR &= ~CAN_MCR_INRQ;

    /* independent watchdog: 10 ms */
    IWDG->KR = 0x5555u;
    IWDG->PR = 0u; /* /4 */
    IWDG->RLR = 80u;
    IWDG->KR = 0xCCCCu;
    IWDG->KR = 0xAAAAu;
}

void board_describe(ecpfw_board_t *b)
{
    b->counts_per_m[0] = 226600.0f; /* ECP-210: 2266 counts/cm after x4 decoding */
    b->counts_per_m[1] = 226600.0f;
    b->dac_bits = 12u;
    b->caps = ECP_CAP_SERIAL | ECP_CAP_CAN | ECP_CAP_LIMIT_SWITCHES | ECP_CAP_AMP_FAULT_IN | ECP_CAP_ESTOP_IN;
    /* dac_full_scale_mn: force at +10 V = amplifier gain (A/V) x motor force constant (N/A) at
     * the rack; the default is a placeholder until identified on the rig. */
}

void board_start_tick(void (*tick_fn)(void), uint32_t period_us)
{
    tick_handler = tick_fn;
    TIM6->PSC = 84u - 1u; /* 1 MHz */
    TIM6->ARR = period_us - 1u;
    TIM6->EGR = TIM_EGR_UG;
    TIM6->SR = 0;
    TIM6->DIER = TIM_DIER_UIE;
    NVIC_SetPriority(TIM6_DAC_IRQn, 1u);
    NVIC_EnableIRQ(TIM6_DAC_IRQn);
    TIM6->CR1 = TIM_CR1_CEN;
}

void TIM6_DAC_IRQHandler(void);
void TIM6_DAC_IRQHandler(void)
{
    if (TIM6->SR & TIM_SR_UIF) {
        TIM6->SR = ~TIM_SR_UIF;
        if (tick_handler != NULL) {
            tick_handler();
        }
    }
}

uint32_t board_time_us(void)
{
    return TIM2->CNT;
}

void board_encoders_read(uint16_t raw[2])
{
    raw[0] = (uint16_t)TIM3->CNT;
    raw[1] = (uint16_t)TIM4->CNT;
}

uint32_t board_inputs(void)
{
    uint32_t pc = GPIOC->IDR;
    uint32_t bits = pc & 0x0Fu; /* PC0..PC3 = LSW1_NEG, LSW1_POS, LSW2_NEG, LSW2_POS (1 = open) */
    if (pc & 0x10u) {           /* PC4: e-stop chain open */
        bits |= ECP_IN_ESTOP;
    }
    if ((GPIOB->IDR & (1u << 1)) == 0u) {
        bits |= ECP_IN_AMP_FAULT;
    }
    return bits;
}

void board_amp_write(uint16_t dac_code, int enable)
{
    if (!enable) {
        GPIOB->BSRR = 1u << (0u + 16u); /* enable low first, then 0 V */
        DAC->DHR12R1 = 2048u;
        return;
    }
    DAC->DHR12R1 = dac_code & 0x0FFFu;
    GPIOB->BSRR = 1u << 0u;
}

size_t board_uart_rx(uint8_t *buf, size_t cap)
{
    uint32_t head = (RX_RING - DMA2_Stream2->NDTR) % RX_RING; /* next byte the DMA will write */
    size_t n = 0;
    if (USART1->SR & USART_SR_ORE) {
        (void)USART1->DR; /* clear the overrun: lost bytes show up as bad frames in the core */
    }
    while (uart_rx_pos != head && n < cap) {
        buf[n++] = uart_rx_ring[uart_rx_pos];
        uart_rx_pos = (uart_rx_pos + 1u) % RX_RING;
    }
    return n;
}

int board_uart_tx_busy(void)
{
    return (DMA2_Stream7->CR & DMA_SxCR_EN) != 0u;
}

void board_uart_tx_start(const uint8_t *buf, size_t n)
{
    DMA2->HIFCR = DMA_HIFCR_CTCIF7 | DMA_HIFCR_CHTIF7 | DMA_HIFCR_CTEIF7 | DMA_HIFCR_CDMEIF7 | DMA_HIFCR_CFEIF7;
    DMA2_Stream7->M0AR = (uint32_t)buf;
    DMA2_Stream7->NDTR = (uint32_t)n;
    DMA2_Stream7->CR = (4u << DMA_SxCR_CHSEL_Pos) | DMA_SxCR_MINC | DMA_SxCR_DIR_0 | DMA_SxCR_EN;
}

int board_can_rx(uint16_t *id, uint8_t data[8], uint8_t *dlc)
{
    uint32_t rir, lo, hi;
    unsigned i;
    if ((CAN1->RF0R & CAN_RF0R_FMP0) == 0u) {
        return 0;
    }
    rir = CAN1->sFIFOMailBox[0].RIR;
    *dlc = (uint8_t)(CAN1->sFIFOMailBox[0].RDTR & 0xFu);
    lo = CAN1->sFIFOMailBox[0].RDLR;
    hi = CAN1->sFIFOMailBox[0].RDHR;
    CAN1->RF0R = CAN_RF0R_RFOM0; /* release the FIFO slot */
    if (rir & (CAN_RI0R_IDE | CAN_RI0R_RTR)) {
        *id = 0x7FFu; /* extended or remote frame: not part of the protocol, the core ignores it */
        *dlc = 0;
        return 1;
    }
    *id = (uint16_t)(rir >> CAN_RI0R_STID_Pos);
    for (i = 0; i < 4u; ++i) {
        data[i] = (uint8_t)(lo >> (8u * i));
        data[i + 4u] = (uint8_t)(hi >> (8u * i));
    }
    return 1;
}

int board_can_tx_free(void)
{
    uint32_t tsr = CAN1->TSR;
    return ((tsr & CAN_TSR_TME0) != 0u) + ((tsr & CAN_TSR_TME1) != 0u) + ((tsr & CAN_TSR_TME2) != 0u);
}

int board_can_tx(uint16_t id, const uint8_t *data, uint8_t dlc)
{
    uint32_t tsr = CAN1->TSR;
    unsigned box, i;
    uint32_t lo = 0, hi = 0;
    if (tsr & CAN_TSR_TME0) {
        box = 0;
    } else if (tsr & CAN_TSR_TME1) {
        box = 1;
    } else if (tsr & CAN_TSR_TME2) {
        box = 2;
    } else {
        return 0;
    }
    for (i = 0; i < 4u && i < dlc; ++i) {
        lo |= (uint32_t)data[i] << (8u * i);
    }
    for (i = 4; i < 8u && i < dlc; ++i) {
        hi |= (uint32_t)data[i] << (8u * (i - 4u));
    }
    CAN1->sTxMailBox[box].TDTR = dlc & 0xFu;
    CAN1->sTxMailBox[box].TDLR = lo;
    CAN1->sTxMailBox[box].TDHR = hi;
    CAN1->sTxMailBox[box].TIR = ((uint32_t)id << CAN_TI0R_STID_Pos) | CAN_TI0R_TXRQ;
    return 1;
}

void board_watchdog_kick(void)
{
    IWDG->KR = 0xAAAAu;
}

uint32_t board_lock(void)
{
    uint32_t primask = __get_PRIMASK();
    __disable_irq();
    return primask;
}

void board_unlock(uint32_t previous)
{
    __set_PRIMASK(previous);
}

void board_fatal(void)
{
    uint32_t last = board_time_us();
    board_amp_write(2048u, 0);
    for (;;) {
        IWDG->KR = 0xAAAAu; /* every pass (10 ms timeout): stay here blinking, not reset-looping */
        if (board_time_us() - last >= 250000u) {
            last += 250000u;
            GPIOD->ODR ^= 1u << 12;
        }
    }
}
