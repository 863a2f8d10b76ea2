/* x86 add-on, part 1: the target decisions, before lanes.cl.
 *
 * Only preprocessor tests of the compiler's predefined target macros
 * (__SSSE3__, __AVX__, __AVX512*__) and builtins: on any other target this
 * file defines nothing.  It sets the hooks of lanes.cl (CW, RCP_ESTIMATE, SQRT_PS)
 * and says which x86 fast paths the later add-on files compile:
 *   ROW_PSHUFB, ROW_VPERMI2, ROW_VPERM2
 *                            the row windows of the 8-lane sampler (x86/rows.cl)
 *   WIDE_SAMPLER             the 16-lane sampler (x86/sample16.cl)
 * (both for the bilinear sampler, INTERP 0, only)
 *   X86_GATHER               the gathers of uint8 / uint16 grey taps (x86/rows.cl)
 * Tested switches (tests/test_engine.py builds each): -DNO_WIDE_COORDS,
 * -DNO_ROW_WINDOWS, -DNO_WIDE_SAMPLER, -DNO_GATHER.
 */

/* CW 16 on AVX-512 CPUs: 16 source positions as one float16 (one zmm
 * instruction where float8 is one ymm: the coordinate function is
 * arithmetic bound, measured 20 % of the gray8 kernel), sampled in one pass
 * (x86/sample16.cl) or as two halves of 8.  (Elsewhere CW = VW: float16
 * built-ins are calls with 512-bit vector arguments, which crash PoCL on AVX2.) */
#if !defined(CW) && PPW >= 16 && VW == 8 && defined(__AVX512F__) && !defined(NO_WIDE_COORDS)
#define CW 16
#endif
#ifdef CW
#define X86_CW CW
#else
#define X86_CW VW
#endif

/* RCP_ESTIMATE(x) (lanes.cl's RECIP): the hardware reciprocal estimate */
#if defined(__has_builtin)
#if X86_CW == 16 && defined(__AVX512F__)
#if __has_builtin(__builtin_ia32_rcp14ps512_mask)
#define RCP_ESTIMATE(x) __builtin_ia32_rcp14ps512_mask((x), (cf)(0.0f), (ushort)0xffff)
#endif
#elif X86_CW == 8 && defined(__AVX512VL__)
#if __has_builtin(__builtin_ia32_rcp14ps256_mask)
#define RCP_ESTIMATE(x) __builtin_ia32_rcp14ps256_mask((x), (cf)(0.0f), (uchar)0xff)
#endif
#elif X86_CW == 8 && defined(__AVX__)
#if __has_builtin(__builtin_ia32_rcpps256)
#define RCP_ESTIMATE(x) __builtin_ia32_rcpps256(x)
#endif
#elif X86_CW == 4 && defined(__SSE__)
#if __has_builtin(__builtin_ia32_rcpps)
#define RCP_ESTIMATE(x) __builtin_ia32_rcpps(x)
#endif
#endif
#endif

/* SQRT_PS(x) (lanes.cl's SQRT_CF): vsqrtps, correctly rounded as sqrt(), where
 * PoCL 3.0 calls an out-of-line _cl_sqrt for a vector sqrt() (found in the
 * generated code of the conic gain: 72 calls per work-group function).
 * 8 lanes (AVX, AVX2) only: the 16-lane coordinates of AVX-512 keep sqrt(). */
#if defined(__has_builtin) && defined(__AVX__) && X86_CW == 8
#if __has_builtin(__builtin_ia32_sqrtps256)
#define SQRT_PS(x) __builtin_ia32_sqrtps256(x)
#endif
#endif

/* ALL_LANES(m) (lanes.cl) for 8 lanes of 0 / -1, AVX without AVX-512VL:
 * their sign bits by one vmovmskps.  There the default's narrowing to char8
 * compiles to eight byte extracts and inserts (vpextrb, and, neg, vpinsrb)
 * per test, found in the generated gray8 code: the interior test of every
 * 8 pixels.  (AVX-512VL narrows with one vpmovdb.) */
#if defined(__has_builtin) && defined(__AVX__) && !defined(__AVX512VL__) && VW == 8
#if __has_builtin(__builtin_ia32_movmskps256)
#define ALL_LANES(m) (__builtin_ia32_movmskps256(as_float8(m)) == 0xFF)
#endif
#endif

/* FLOOR_VF(x) (samplers/bilinear.cl): floor of 8 float lanes as one vroundps
 * (round down, exceptions suppressed), where the portable floor without
 * floor() takes a truncation, a conversion back, a compare and a subtract.
 * Exact either way: floor(x), and x - floor(x), for the finite, clamped
 * positions the sampler floors. */
#if INTERP == 0 && defined(__has_builtin) && defined(__AVX__) && VW == 8 && !defined(NO_FLOOR_PS)
#if __has_builtin(__builtin_ia32_roundps256)
#define FLOOR_VF(x) __builtin_ia32_roundps256((x), 0x9)
#endif
#endif

/* the row windows (x86/rows.cl): SSSE3 pshufb; AVX-512VL vpermi2 (a two-source
 * permute), else AVX2 vpermps (two one-source permutes and a blend: float32 grey) */
#if INTERP == 0 && VW == 8 && defined(__ENDIAN_LITTLE__) && defined(__has_builtin) && \
    !defined(NO_ROW_WINDOWS)
#if defined(__SSSE3__)
#if __has_builtin(__builtin_ia32_pshufb128)
#define ROW_PSHUFB 1
#endif
#endif
#if defined(__AVX512VL__)
#if __has_builtin(__builtin_ia32_vpermi2varps256) && __has_builtin(__builtin_ia32_vpermi2vard256)
#define ROW_VPERMI2 1
#endif
#elif defined(__AVX2__) && !defined(NO_ROW_VPERM2)
#if __has_builtin(__builtin_ia32_permvarsf256)
#define ROW_VPERM2 1
#endif
#endif
#endif

/* the gathers (x86/rows.cl): AVX2 vpgatherdd for the taps of interior uint8 and
 * uint16 grey lanes the row windows miss */
#if INTERP == 0 && VW == 8 && CHANNELS == 1 && DTYPE != 2 && defined(__AVX2__) && \
    defined(__has_builtin) && defined(__ENDIAN_LITTLE__) && !defined(NO_ROW_WINDOWS) && \
    !defined(NO_GATHER)
#if __has_builtin(__builtin_ia32_gatherd_d256)
#define X86_GATHER 1
#endif
#endif

/* the 16-lane sampler (x86/sample16.cl): AVX-512BW and DQ, grey and uint8 RGB / RGBA */
#if INTERP == 0 && X86_CW == 16 && defined(__AVX512BW__) && defined(__AVX512DQ__) && \
    defined(__has_builtin) && defined(__ENDIAN_LITTLE__) && !defined(NO_WIDE_SAMPLER)
#if !__has_builtin(__builtin_ia32_cvtd2mask512) || !__has_builtin(__builtin_ia32_rndscaleps_mask) \
    || !__has_builtin(__builtin_ia32_pshufb512) || !__has_builtin(__builtin_ia32_permvarsi512)
/* (every clang that has the permutes below has these; the sampler uses them all) */
#elif CHANNELS == 1 && DTYPE == 2
#if __has_builtin(__builtin_ia32_vpermi2varps512)
#define WIDE_SAMPLER 1
#endif
#elif CHANNELS == 1
#if __has_builtin(__builtin_ia32_permvarhi512)
#define WIDE_SAMPLER 1
#endif
#elif CHANNELS == 4 && DTYPE == 0
#if __has_builtin(__builtin_ia32_vpermi2vard512)
#define WIDE_SAMPLER 1
#endif
#elif CHANNELS == 3 && DTYPE == 0
#if __has_builtin(__builtin_ia32_vpermi2varhi512)
#define WIDE_SAMPLER 1
#endif
#endif
#endif
