/*
 * ecp_compiler.h - compile-time checks and compiler hints for the firmware core, in C99.
 *
 * ECP_STATIC_ASSERT(cond, name): a compile error (negative array size) unless cond holds; at file
 * scope of one .c file (C99 does not allow a typedef to be repeated).
 * ECP_MUST_CHECK: marks a function whose result says whether it worked; GCC and Clang warn (and,
 * with -Werror, fail) when a caller drops it. Other compilers see nothing.
 */
#ifndef ECP_COMPILER_H
#define ECP_COMPILER_H

#define ECP_STATIC_ASSERT(cond, name) typedef char ecp_static_assert_##name[(cond) ? 1 : -1]

#if defined(__GNUC__) || defined(__clang__)
#define ECP_MUST_CHECK __attribute__((warn_unused_result))
#else
#define ECP_MUST_CHECK
#endif

#endif /* ECP_COMPILER_H */
