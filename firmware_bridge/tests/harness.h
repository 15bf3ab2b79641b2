/*
 * harness.h - a tiny test harness: no framework, no allocation.
 *
 *   TEST(name) { CHECK(expr); CHECK_EQ(a, b); }
 *   int main(void) { RUN(name); ...; return harness_report("ecpfw"); }
 *
 * A test passes when none of its checks failed. The summary line "<tag>: N passed, M failed"
 * is the plain closing line that CI log readers understand.
 */
#ifndef ECP_HARNESS_H
#define ECP_HARNESS_H

#include <stdio.h>

static int harness_checks_failed;
static int harness_tests_passed;
static int harness_tests_failed;

#define CHECK(expr)                                                                  \
    do {                                                                             \
        if (!(expr)) {                                                               \
            harness_checks_failed++;                                                 \
            fprintf(stderr, "  %s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #expr); \
        }                                                                            \
    } while (0)

#define CHECK_EQ(a, b)                                                                         \
    do {                                                                                       \
        long long harness_a_ = (long long)(a), harness_b_ = (long long)(b);                    \
        if (harness_a_ != harness_b_) {                                                        \
            harness_checks_failed++;                                                           \
            fprintf(stderr, "  %s:%d: CHECK_EQ failed: %s == %s (%lld vs %lld)\n", __FILE__,   \
                    __LINE__, #a, #b, harness_a_, harness_b_);                                 \
        }                                                                                      \
    } while (0)

#define TEST(name) static void name(void)

#define RUN(name)                                                   \
    do {                                                            \
        int harness_before_ = harness_checks_failed;                \
        name();                                                     \
        if (harness_checks_failed == harness_before_) {             \
            harness_tests_passed++;                                 \
        } else {                                                    \
            harness_tests_failed++;                                 \
            fprintf(stderr, "FAIL %s\n", #name);                    \
        }                                                           \
    } while (0)

static int harness_report(const char *tag)
{
    printf("%s: %d passed, %d failed\n", tag, harness_tests_passed, harness_tests_failed);
    return harness_tests_failed == 0 ? 0 : 1;
}

#endif /* ECP_HARNESS_H */
