/*
 * stm32f407_regs.h - the STM32F407 registers, bits and core intrinsics used by this port.
 *
 * A self-contained subset of ST's CMSIS device header, because stm32f4xx.h is not packaged for
 * the build machines. Names, types and semantics follow CMSIS (stm32f407xx.h + core_cm4.h), so
 * board_stm32f4.c also compiles against the vendor headers. Every base address, register offset
 * (reserved padding included), bit position and IRQ number below was checked against
 * stm32f407xx.h (STMicroelectronics/cmsis_device_f4), core_cm4.h (ARM CMSIS 5) and RM0090.
 * Add a definition here only together with its use, checked the same way.
 */
#ifndef STM32F407_REGS_H
#define STM32F407_REGS_H

#include <stddef.h>
#include <stdint.h>

/* ---- interrupts ---------------------------------------------------------------------------- */

#define __NVIC_PRIO_BITS 4U /* STM32F4: 16 priority levels, in the top 4 bits of each IP byte */

typedef enum {
    TIM6_DAC_IRQn = 54 /* TIM6 global and DAC1&2 underrun error interrupts */
} IRQn_Type;

/* ---- peripheral register blocks ------------------------------------------------------------ */

typedef struct {
    volatile uint32_t CR;       /* 0x00 */
    volatile uint32_t PLLCFGR;  /* 0x04 */
    volatile uint32_t CFGR;     /* 0x08 */
    volatile uint32_t CIR;      /* 0x0C */
    volatile uint32_t AHB1RSTR; /* 0x10 */
    volatile uint32_t AHB2RSTR; /* 0x14 */
    volatile uint32_t AHB3RSTR; /* 0x18 */
    uint32_t RESERVED0;         /* 0x1C */
    volatile uint32_t APB1RSTR; /* 0x20 */
    volatile uint32_t APB2RSTR; /* 0x24 */
    uint32_t RESERVED1[2];      /* 0x28-0x2C */
    volatile uint32_t AHB1ENR;  /* 0x30 */
    volatile uint32_t AHB2ENR;  /* 0x34 */
    volatile uint32_t AHB3ENR;  /* 0x38 */
    uint32_t RESERVED2;         /* 0x3C */
    volatile uint32_t APB1ENR;  /* 0x40 */
    volatile uint32_t APB2ENR;  /* 0x44 */
} RCC_TypeDef;

typedef struct {
    volatile uint32_t CR;  /* 0x00 */
    volatile uint32_t CSR; /* 0x04 */
} PWR_TypeDef;

typedef struct {
    volatile uint32_t ACR; /* 0x00 */
} FLASH_TypeDef;

typedef struct {
    volatile uint32_t MODER;   /* 0x00 */
    volatile uint32_t OTYPER;  /* 0x04 */
    volatile uint32_t OSPEEDR; /* 0x08 */
    volatile uint32_t PUPDR;   /* 0x0C */
    volatile uint32_t IDR;     /* 0x10 */
    volatile uint32_t ODR;     /* 0x14 */
    volatile uint32_t BSRR;    /* 0x18 */
    volatile uint32_t LCKR;    /* 0x1C */
    volatile uint32_t AFR[2];  /* 0x20-0x24 */
} GPIO_TypeDef;

typedef struct {
    volatile uint32_t CR1;   /* 0x00 */
    volatile uint32_t CR2;   /* 0x04 */
    volatile uint32_t SMCR;  /* 0x08 */
    volatile uint32_t DIER;  /* 0x0C */
    volatile uint32_t SR;    /* 0x10 */
    volatile uint32_t EGR;   /* 0x14 */
    volatile uint32_t CCMR1; /* 0x18 */
    volatile uint32_t CCMR2; /* 0x1C */
    volatile uint32_t CCER;  /* 0x20 */
    volatile uint32_t CNT;   /* 0x24 */
    volatile uint32_t PSC;   /* 0x28 */
    volatile uint32_t ARR;   /* 0x2C */
} TIM_TypeDef;

typedef struct {
    volatile uint32_t CR;      /* 0x00 */
    volatile uint32_t SWTRIGR; /* 0x04 */
    volatile uint32_t DHR12R1; /* 0x08 */
} DAC_TypeDef;

typedef struct {
    volatile uint32_t SR;  /* 0x00 */
    volatile uint32_t DR;  /* 0x04 */
    volatile uint32_t BRR; /* 0x08 */
    volatile uint32_t CR1; /* 0x0C */
    volatile uint32_t CR2; /* 0x10 */
    volatile uint32_t CR3; /* 0x14 */
} USART_TypeDef;

typedef struct {
    volatile uint32_t LISR;  /* 0x00 */
    volatile uint32_t HISR;  /* 0x04 */
    volatile uint32_t LIFCR; /* 0x08 */
    volatile uint32_t HIFCR; /* 0x0C */
} DMA_TypeDef;

typedef struct {
    volatile uint32_t CR;   /* 0x00 */
    volatile uint32_t NDTR; /* 0x04 */
    volatile uint32_t PAR;  /* 0x08 */
    volatile uint32_t M0AR; /* 0x0C */
    volatile uint32_t M1AR; /* 0x10 */
    volatile uint32_t FCR;  /* 0x14 */
} DMA_Stream_TypeDef;

typedef struct {
    volatile uint32_t TIR;  /* 0x00 */
    volatile uint32_t TDTR; /* 0x04 */
    volatile uint32_t TDLR; /* 0x08 */
    volatile uint32_t TDHR; /* 0x0C */
} CAN_TxMailBox_TypeDef;

typedef struct {
    volatile uint32_t RIR;  /* 0x00 */
    volatile uint32_t RDTR; /* 0x04 */
    volatile uint32_t RDLR; /* 0x08 */
    volatile uint32_t RDHR; /* 0x0C */
} CAN_FIFOMailBox_TypeDef;

typedef struct {
    volatile uint32_t FR1;
    volatile uint32_t FR2;
} CAN_FilterRegister_TypeDef;

typedef struct {
    volatile uint32_t MCR;                      /* 0x000 */
    volatile uint32_t MSR;                      /* 0x004 */
    volatile uint32_t TSR;                      /* 0x008 */
    volatile uint32_t RF0R;                     /* 0x00C */
    volatile uint32_t RF1R;                     /* 0x010 */
    volatile uint32_t IER;                      /* 0x014 */
    volatile uint32_t ESR;                      /* 0x018 */
    volatile uint32_t BTR;                      /* 0x01C */
    uint32_t RESERVED0[88];                     /* 0x020-0x17F */
    CAN_TxMailBox_TypeDef sTxMailBox[3];        /* 0x180-0x1AC */
    CAN_FIFOMailBox_TypeDef sFIFOMailBox[2];    /* 0x1B0-0x1CC */
    uint32_t RESERVED1[12];                     /* 0x1D0-0x1FF */
    volatile uint32_t FMR;                      /* 0x200 */
    volatile uint32_t FM1R;                     /* 0x204 */
    uint32_t RESERVED2;                         /* 0x208 */
    volatile uint32_t FS1R;                     /* 0x20C */
    uint32_t RESERVED3;                         /* 0x210 */
    volatile uint32_t FFA1R;                    /* 0x214 */
    uint32_t RESERVED4;                         /* 0x218 */
    volatile uint32_t FA1R;                     /* 0x21C */
    uint32_t RESERVED5[8];                      /* 0x220-0x23F */
    CAN_FilterRegister_TypeDef sFilterRegister[28]; /* 0x240-0x31C */
} CAN_TypeDef;

typedef struct {
    volatile uint32_t KR;  /* 0x00 */
    volatile uint32_t PR;  /* 0x04 */
    volatile uint32_t RLR; /* 0x08 */
    volatile uint32_t SR;  /* 0x0C */
} IWDG_TypeDef;

/* Cortex-M4 core peripherals (core_cm4.h): only the registers this port touches. */
typedef struct {
    volatile uint32_t ISER[8];  /* 0x000 interrupt set-enable */
    uint32_t RESERVED0[184];    /* 0x020-0x2FF: ICER, ISPR, ICPR, IABR and their padding */
    volatile uint8_t IP[240];   /* 0x300 interrupt priority, one byte per IRQ */
} NVIC_Type;

typedef struct {
    uint32_t RESERVED0[34];   /* 0x000-0x087: CPUID .. ISAR[4] and padding */
    volatile uint32_t CPACR;  /* 0x088 coprocessor access control */
} SCB_Type;

/* Compile-time proof of the layouts with reserved padding (a wrong offset fails the build). */
#define REGS_OFFSET_IS(type, member, offset) \
    typedef char type##_##member##_at_##offset[(offsetof(type, member) == (offset)) ? 1 : -1]
REGS_OFFSET_IS(RCC_TypeDef, AHB1ENR, 0x30);
REGS_OFFSET_IS(RCC_TypeDef, APB1ENR, 0x40);
REGS_OFFSET_IS(RCC_TypeDef, APB2ENR, 0x44);
REGS_OFFSET_IS(GPIO_TypeDef, AFR, 0x20);
REGS_OFFSET_IS(TIM_TypeDef, ARR, 0x2C);
REGS_OFFSET_IS(USART_TypeDef, CR3, 0x14);
REGS_OFFSET_IS(CAN_TypeDef, sTxMailBox, 0x180);
REGS_OFFSET_IS(CAN_TypeDef, sFIFOMailBox, 0x1B0);
REGS_OFFSET_IS(CAN_TypeDef, FMR, 0x200);
REGS_OFFSET_IS(CAN_TypeDef, FA1R, 0x21C);
REGS_OFFSET_IS(CAN_TypeDef, sFilterRegister, 0x240);
REGS_OFFSET_IS(NVIC_Type, IP, 0x300);
REGS_OFFSET_IS(SCB_Type, CPACR, 0x88);
#undef REGS_OFFSET_IS

/* ---- memory map ---------------------------------------------------------------------------- */

#define PERIPH_BASE 0x40000000UL
#define APB1PERIPH_BASE PERIPH_BASE
#define APB2PERIPH_BASE (PERIPH_BASE + 0x00010000UL)
#define AHB1PERIPH_BASE (PERIPH_BASE + 0x00020000UL)

#define TIM2_BASE (APB1PERIPH_BASE + 0x0000UL)
#define TIM3_BASE (APB1PERIPH_BASE + 0x0400UL)
#define TIM4_BASE (APB1PERIPH_BASE + 0x0800UL)
#define TIM6_BASE (APB1PERIPH_BASE + 0x1000UL)
#define IWDG_BASE (APB1PERIPH_BASE + 0x3000UL)
#define CAN1_BASE (APB1PERIPH_BASE + 0x6400UL)
#define PWR_BASE (APB1PERIPH_BASE + 0x7000UL)
#define DAC_BASE (APB1PERIPH_BASE + 0x7400UL)
#define USART1_BASE (APB2PERIPH_BASE + 0x1000UL)
#define GPIOA_BASE (AHB1PERIPH_BASE + 0x0000UL)
#define GPIOB_BASE (AHB1PERIPH_BASE + 0x0400UL)
#define GPIOC_BASE (AHB1PERIPH_BASE + 0x0800UL)
#define GPIOD_BASE (AHB1PERIPH_BASE + 0x0C00UL)
#define RCC_BASE (AHB1PERIPH_BASE + 0x3800UL)
#define FLASH_R_BASE (AHB1PERIPH_BASE + 0x3C00UL)
#define DMA2_BASE (AHB1PERIPH_BASE + 0x6400UL)
#define DMA2_Stream2_BASE (DMA2_BASE + 0x040UL)
#define DMA2_Stream7_BASE (DMA2_BASE + 0x0B8UL)
#define NVIC_BASE 0xE000E100UL
#define SCB_BASE 0xE000ED00UL

#define TIM2 ((TIM_TypeDef *)TIM2_BASE)
#define TIM3 ((TIM_TypeDef *)TIM3_BASE)
#define TIM4 ((TIM_TypeDef *)TIM4_BASE)
#define TIM6 ((TIM_TypeDef *)TIM6_BASE)
#define IWDG ((IWDG_TypeDef *)IWDG_BASE)
#define CAN1 ((CAN_TypeDef *)CAN1_BASE)
#define PWR ((PWR_TypeDef *)PWR_BASE)
#define DAC ((DAC_TypeDef *)DAC_BASE)
#define USART1 ((USART_TypeDef *)USART1_BASE)
#define GPIOA ((GPIO_TypeDef *)GPIOA_BASE)
#define GPIOB ((GPIO_TypeDef *)GPIOB_BASE)
#define GPIOC ((GPIO_TypeDef *)GPIOC_BASE)
#define GPIOD ((GPIO_TypeDef *)GPIOD_BASE)
#define RCC ((RCC_TypeDef *)RCC_BASE)
#define FLASH ((FLASH_TypeDef *)FLASH_R_BASE)
#define DMA2 ((DMA_TypeDef *)DMA2_BASE)
#define DMA2_Stream2 ((DMA_Stream_TypeDef *)DMA2_Stream2_BASE)
#define DMA2_Stream7 ((DMA_Stream_TypeDef *)DMA2_Stream7_BASE)
#define NVIC ((NVIC_Type *)NVIC_BASE)
#define SCB ((SCB_Type *)SCB_BASE)

/* ---- register bits ------------------------------------------------------------------------- */

#define RCC_CR_HSEON (0x1UL << 16)
#define RCC_CR_HSERDY (0x1UL << 17)
#define RCC_CR_PLLON (0x1UL << 24)
#define RCC_CR_PLLRDY (0x1UL << 25)

#define RCC_PLLCFGR_PLLM_Pos 0U
#define RCC_PLLCFGR_PLLN_Pos 6U
#define RCC_PLLCFGR_PLLP_Pos 16U /* field 0 = /2 */
#define RCC_PLLCFGR_PLLSRC_HSE (0x1UL << 22)
#define RCC_PLLCFGR_PLLQ_Pos 24U

#define RCC_CFGR_SW_PLL 0x00000002U
#define RCC_CFGR_SWS (0x3UL << 2)
#define RCC_CFGR_SWS_PLL 0x00000008U
#define RCC_CFGR_HPRE_DIV1 0x00000000U
#define RCC_CFGR_PPRE1_DIV4 0x00001400U
#define RCC_CFGR_PPRE2_DIV2 0x00008000U

#define RCC_AHB1ENR_GPIOAEN (0x1UL << 0)
#define RCC_AHB1ENR_GPIOBEN (0x1UL << 1)
#define RCC_AHB1ENR_GPIOCEN (0x1UL << 2)
#define RCC_AHB1ENR_GPIODEN (0x1UL << 3)
#define RCC_AHB1ENR_DMA2EN (0x1UL << 22)

#define RCC_APB1ENR_TIM2EN (0x1UL << 0)
#define RCC_APB1ENR_TIM3EN (0x1UL << 1)
#define RCC_APB1ENR_TIM4EN (0x1UL << 2)
#define RCC_APB1ENR_TIM6EN (0x1UL << 4)
#define RCC_APB1ENR_CAN1EN (0x1UL << 25)
#define RCC_APB1ENR_PWREN (0x1UL << 28)
#define RCC_APB1ENR_DACEN (0x1UL << 29)

#define RCC_APB2ENR_USART1EN (0x1UL << 4)

#define PWR_CR_VOS (0x1UL << 14) /* regulator scale 1, needed for 168 MHz */

#define FLASH_ACR_LATENCY_5WS 0x00000005U
#define FLASH_ACR_PRFTEN (0x1UL << 8)
#define FLASH_ACR_ICEN (0x1UL << 9)
#define FLASH_ACR_DCEN (0x1UL << 10)

#define TIM_CR1_CEN (0x1UL << 0)
#define TIM_SMCR_SMS_0 (0x1UL << 0)
#define TIM_SMCR_SMS_1 (0x2UL << 0)
#define TIM_DIER_UIE (0x1UL << 0)
#define TIM_SR_UIF (0x1UL << 0)
#define TIM_EGR_UG (0x1UL << 0)
#define TIM_CCMR1_CC1S_0 (0x1UL << 0)
#define TIM_CCMR1_IC1F_Pos 4U
#define TIM_CCMR1_CC2S_0 (0x1UL << 8)
#define TIM_CCMR1_IC2F_Pos 12U
#define TIM_CCER_CC2P (0x1UL << 5) /* inverts TI2: reverses an encoder's count direction */

#define DAC_CR_EN1 (0x1UL << 0)

#define USART_SR_ORE (0x1UL << 3)
#define USART_CR1_RE (0x1UL << 2)
#define USART_CR1_TE (0x1UL << 3)
#define USART_CR1_UE (0x1UL << 13)
#define USART_CR3_DMAR (0x1UL << 6)
#define USART_CR3_DMAT (0x1UL << 7)

#define DMA_SxCR_EN (0x1UL << 0)
#define DMA_SxCR_DIR_0 (0x1UL << 6) /* DIR = 01: memory to peripheral */
#define DMA_SxCR_CIRC (0x1UL << 8)
#define DMA_SxCR_MINC (0x1UL << 10)
#define DMA_SxCR_CHSEL_Pos 25U
#define DMA_HIFCR_CFEIF7 (0x1UL << 22)
#define DMA_HIFCR_CDMEIF7 (0x1UL << 24)
#define DMA_HIFCR_CTEIF7 (0x1UL << 25)
#define DMA_HIFCR_CHTIF7 (0x1UL << 26)
#define DMA_HIFCR_CTCIF7 (0x1UL << 27)

#define CAN_MCR_INRQ (0x1UL << 0)
#define CAN_MCR_TXFP (0x1UL << 2)
#define CAN_MCR_ABOM (0x1UL << 6)
#define CAN_MSR_INAK (0x1UL << 0)
#define CAN_TSR_TME0 (0x1UL << 26)
#define CAN_TSR_TME1 (0x1UL << 27)
#define CAN_TSR_TME2 (0x1UL << 28)
#define CAN_RF0R_FMP0 (0x3UL << 0)
#define CAN_RF0R_RFOM0 (0x1UL << 5)
#define CAN_BTR_BRP_Pos 0U /* fields hold value - 1 */
#define CAN_BTR_TS1_Pos 16U
#define CAN_BTR_TS2_Pos 20U
#define CAN_BTR_SJW_Pos 24U
#define CAN_TI0R_TXRQ (0x1UL << 0)
#define CAN_TI0R_STID_Pos 21U
#define CAN_RI0R_RTR (0x1UL << 1)
#define CAN_RI0R_IDE (0x1UL << 2)
#define CAN_RI0R_STID_Pos 21U
#define CAN_FMR_FINIT (0x1UL << 0)

/* ---- core intrinsics (CMSIS names; GCC inline assembly) ------------------------------------ */

static inline uint32_t __get_PRIMASK(void)
{
    uint32_t result;
    __asm__ volatile("mrs %0, primask" : "=r"(result)::"memory");
    return result;
}

static inline void __set_PRIMASK(uint32_t primask)
{
    __asm__ volatile("msr primask, %0" ::"r"(primask) : "memory");
}

static inline void __disable_irq(void)
{
    __asm__ volatile("cpsid i" ::: "memory");
}

static inline void __DSB(void)
{
    __asm__ volatile("dsb 0xF" ::: "memory");
}

static inline void __ISB(void)
{
    __asm__ volatile("isb 0xF" ::: "memory");
}

/* Device interrupts only (IRQn >= 0), as the port never configures a system exception. */
static inline void NVIC_EnableIRQ(IRQn_Type IRQn)
{
    NVIC->ISER[(uint32_t)IRQn >> 5] = 1UL << ((uint32_t)IRQn & 0x1FUL);
}

static inline void NVIC_SetPriority(IRQn_Type IRQn, uint32_t priority)
{
    NVIC->IP[(uint32_t)IRQn] = (uint8_t)((priority << (8U - __NVIC_PRIO_BITS)) & 0xFFUL);
}

#endif /* STM32F407_REGS_H */
