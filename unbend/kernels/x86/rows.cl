/* x86 add-on, part 2: row windows for the 8-lane sampler (samplers/bilinear.cl),
 * joined after pixels.cl.
 *
 * Where the 8 lanes' interior taps lie in a short run of each of three rows,
 * the run is loaded whole and the taps are picked out of it by shuffles or
 * permutes instead of one load per lane: ROW_PSHUFB (SSSE3 pshufb: uint8
 * grey and RGB, uint16 grey), ROW_VPERMI2 (AVX-512VL vpermi2ps / vpermi2d:
 * float32 grey, uint8 RGBA); and uint8 RGB / RGBA results interleaved by
 * pshufb.  Bit-identical to the portable loads and stores, which
 * -DNO_ROW_WINDOWS selects (x86/target.cl; tests/test_engine.py builds both).
 *
 * Hooks defined here (samplers/bilinear.cl, README.md), each only for the formats it
 * serves:
 *   SAMPLER_TAPS_C1(src, W, H, interior, cx, y0, &A0, &B0, &A1, &B1)
 *   SAMPLER_TAPS_C3(src, W, H, interior, cx, y0, &A0_0, .. &B1_2)   (12 taps)
 *       the interior taps of one-channel / RGB lanes; 0 where the window
 *       does not apply (the portable loads run)
 *   SAMPLER_INTERIOR(src, q, W, H, interior, cx, y0, wx, wy)
 *       samples and stores interior lanes itself; 0 where it does not apply
 *   SAMPLER_STORE_C3(q, R, G, B), SAMPLER_STORE_C4(q, R, G, B, A)
 *       the interleaved store of the converted channels
 * and the entry point's (entry.cl):
 *   SAMPLER_PAIR(src, dst, W, H, v, u0, ug0, bx0, by0, u1, ug1, bx1, by1)
 *       two interior 8-lane groups at once (x86_pair, at the end); 0: one at a time
 */

/* PERM2_PS(lo, i, hi): lane i (0..15) of the 16 floats lo | hi for each of 8
 * lanes: one vpermi2ps (AVX-512VL), or on AVX2 a vpermps of each half (which
 * reads the index's low 3 bits) and a blend on i > 7 */
#if defined(ROW_VPERMI2)
#define PERM2_PS(lo, i, hi) __builtin_ia32_vpermi2varps256((lo), (i), (hi))
#elif defined(ROW_VPERM2)
#define PERM2_PS(lo, i, hi) ((i) > 7 ? __builtin_ia32_permvarsf256((hi), (i))                \
                                     : __builtin_ia32_permvarsf256((lo), (i)))
#endif
/* Software prefetch of the source rows ahead.  A work item samples its 64
 * columns row after row (16 rows: entry.cl), so its source reads step down
 * the image in short runs of each of some 18 rows, which the hardware
 * prefetchers do not follow: the source's L2 misses held the 8-lane sampler
 * back as much as its arithmetic (uint8 RGBA at 1080p: 1.2-1.4x the kernel's
 * speed with the prefetch, measured on Zen 3).  Each group the row windows
 * test (and each interior uint8 RGBA group) prefetches the cache line
 * PREFETCH_ROWS source rows below its first lane's top tap (the row clamped
 * to the last), which the rows below it will read: medians by format 1.00x
 * (uint8 grey) to 1.15x (uint8 RGBA) the kernel's speed (same-process A/B,
 * 50 lens x format cases at 1280x960).  The pairs of groups and uint8 RGBA also prefetch,
 * for writing, their output two rows below (PREFETCH_OUT): 1.00-1.13x more on
 * float32 and uint16 grey, neutral on uint8.  Hints: no fault, no effect on any
 * result.  -DNO_PREFETCH: none. */
#if !defined(NO_PREFETCH) && defined(__has_builtin)
#if __has_builtin(__builtin_prefetch)
#define X86_PREFETCH 1
#endif
#endif
#ifndef PREFETCH_ROWS
#define PREFETCH_ROWS 3
#endif
#ifdef X86_PREFETCH
/* the line at column x (in pix_t) of source row y + PREFETCH_ROWS, rows `pitch` apart */
#define PREFETCH_AHEAD(x, y, pitch)                                                         \
    __builtin_prefetch(src + ((y) + PREFETCH_ROWS < H ? (y) + PREFETCH_ROWS : H - 1) * (pitch) + (x))
/* the line of the output two rows below q (rows `pitch` apart), for writing */
#define PREFETCH_OUT(q, pitch) __builtin_prefetch((q) + 2 * (pitch), 1)
#else
#define PREFETCH_AHEAD(x, y, pitch)
#define PREFETCH_OUT(q, pitch)
#endif

#ifdef ROW_PSHUFB
typedef struct __attribute__((packed)) { uchar16 v; } u128_unaligned;
#define W16AT(p) (((__global const u128_unaligned *)(p))->v)       /* unaligned 16 bytes */
#define PSHUFB(w, i) as_uchar16(__builtin_ia32_pshufb128(as_char16(w), as_char16(i)))
/* pshufb indices that read byte i (0..31) of a 32-byte window from its low
 * 16 bytes (lo) and from its high 16 (hi): an index with the high bit set
 * gives 0, so PSHUFB(low half, lo) | PSHUFB(high half, hi) is byte i */
#define HALVES(i, lo, hi) const uchar16 hm_##i = as_uchar16(i >= (uchar16)(16)) & (uchar16)(0x80); \
        const uchar16 lo = i | hm_##i, hi = i | (hm_##i ^ (uchar16)(0x80));
#endif
/* (select() and min() are avoided here: PoCL 3.0 compiles select() on
 * uchar8 / ushort8 and min() on int to out-of-line calls, 15 of them in the
 * gray8 kernel, where ?: is the same blend, inline) */
/* The window test, in sample_store (interior only: cx = x0, cy0 = y0):
 * every lane's pair column within `span` pixels of the first lane's (wxlo),
 * every lane's top row wylo or wylo + 1 (wdy 0 or 1), and the three rows and
 * `room` columns from wxlo inside the image.  Declares wxlo, wylo, wdy,
 * wo = cx - wxlo and window (the test's result). */
#define ROW_WINDOW(span, room) ROW_WINDOW_K(, span, room)
/* the same on cx##k, y0##k, declaring wxlo##k .. window##k (x86_pair_c1: two groups) */
#define ROW_WINDOW_K(k, span, room)                                                         \
    ROW_WINDOW_VARS_K(k)                                                                    \
    const int window##k = ROW_WINDOW_FITS_K(k, span, room)
/* its two parts: the variables, and the test for one span and room (the short
 * windows below test two spans on the same variables) */
#define ROW_WINDOW_VARS_K(k)                                                                \
    const int wxlo##k = LANE(cx##k, 0);                                                     \
    const int wylo##k = LANE(y0##k, 0) < LANE(y0##k, 7) ? LANE(y0##k, 0) : LANE(y0##k, 7); \
    const vi wdy##k = y0##k - wylo##k, wo##k = cx##k - wxlo##k;
#define ROW_WINDOW_FITS_K(k, span, room)                                                    \
    (interior &                                                                             \
     ALL_LANES((as_uint8(wo##k) <= (uint8)(span)) & (as_uint8(wdy##k) <= (uint8)(1u))) &   \
     (wylo##k + 2 <= H - 1) & (wxlo##k + (room) <= W))
#if DTYPE == 0 && CHANNELS == 1 && defined(ROW_PSHUFB)
/* the taps of a window that passed ROW_WINDOW (x86_taps_c1 below, x86_pair).
 * x86 (SSSE3): the 8 lanes' taps usually lie in a 16-byte window of
 * each of at most three rows (wylo .. wylo + 2, starting at the first
 * lane's column wxlo): one unaligned 16-byte load per row and one
 * byte shuffle (pshufb) per row give all 16 taps of the row, instead
 * of 16 scalar loads.  Where the lanes' columns span more than 15
 * bytes, their rows more than two, or a window would leave the
 * image, x86_taps_c1 returns 0 and samplers/bilinear.cl loads per lane.  Interior only (no
 * clamping there: cx = x0, cy0 = y0).  Measured on an AVX-512 Xeon,
 * 1080p gray8: about 15 % off the kernel time. */
INLINE void x86_window_taps_c1(__global const pix_t *restrict src, const int W, const int wxlo,
                               const int wylo, const vi wdy, const vi wo,
                               vf *A0_0, vf *B0_0, vf *A1_0, vf *B1_0)
{
    const uchar8 ia = convert_uchar8(wo);
    const uchar16 idx = (uchar16)(ia, ia + (uchar8)(1));
    __global const pix_t *row = src + wylo * W + wxlo;
    const uchar16 s0 = PSHUFB(W16AT(row), idx);
    const uchar16 s1 = PSHUFB(W16AT(row + W), idx);
    const uchar16 s2 = PSHUFB(W16AT(row + 2 * W), idx);
    const char8 down = convert_char8(wdy != 0);     /* the lane's top row is wylo + 1 */
    *A0_0 = TO_F(convert_int8(down ? s1.lo : s0.lo));
    *B0_0 = TO_F(convert_int8(down ? s1.hi : s0.hi));
    *A1_0 = TO_F(convert_int8(down ? s2.lo : s1.lo));
    *B1_0 = TO_F(convert_int8(down ? s2.hi : s1.hi));
}
#define X86_WINDOW_TAPS_C1 1
#elif DTYPE == 1 && CHANNELS == 1 && defined(ROW_PSHUFB)
/* uint16 grey: the row windows of the uint8 path with 2-byte pixels: 32
 * bytes per row from the first lane's pixel, every lane's pair within 14
 * pixels of it; tap a and tap b of the 8 lanes are one 16-byte result each
 * (two shuffles: one per half of the window). */
INLINE void x86_window_taps_c1(__global const pix_t *restrict src, const int W, const int wxlo,
                               const int wylo, const vi wdy, const vi wo,
                               vf *A0_0, vf *B0_0, vf *A1_0, vf *B1_0)
{
    /* byte k of lane j's pixel o_j: 2 o_j + k; tap b: + 2 */
    const uchar8 b2 = convert_uchar8(2 * wo);
    const uchar16 ia = (uchar16)(b2, b2 + (uchar8)(1)).s08192a3b4c5d6e7f;
    const uchar16 ib = ia + (uchar16)(2);
    HALVES(ia, la, ha) HALVES(ib, lb, hb)
    __global const uchar *row = (__global const uchar *)(src + wylo * W + wxlo);
#define ROW2(n, p) const uchar16 wl##n = W16AT(p), wh##n = W16AT((p) + 16);                    \
    const uchar16 ta##n = PSHUFB(wl##n, la) | PSHUFB(wh##n, ha);                               \
    const uchar16 tb##n = PSHUFB(wl##n, lb) | PSHUFB(wh##n, hb);
    ROW2(0, row) ROW2(1, row + 2 * W) ROW2(2, row + 4 * W)
#undef ROW2
    const short8 down = convert_short8(wdy != 0);
    *A0_0 = TO_F(convert_int8(down ? as_ushort8(ta1) : as_ushort8(ta0)));
    *B0_0 = TO_F(convert_int8(down ? as_ushort8(tb1) : as_ushort8(tb0)));
    *A1_0 = TO_F(convert_int8(down ? as_ushort8(ta2) : as_ushort8(ta1)));
    *B1_0 = TO_F(convert_int8(down ? as_ushort8(tb2) : as_ushort8(tb1)));
}
#define X86_WINDOW_TAPS_C1 1
#elif DTYPE == 2 && CHANNELS == 1 && (defined(ROW_VPERMI2) || defined(ROW_VPERM2))
/* float32 grey, AVX-512VL or AVX2: 16 floats (two 32-byte loads) of each of
 * three rows from the first lane's pixel, every lane's pair within 14 pixels
 * of it; tap a and tap b of the 8 lanes are one two-source permute each
 * (PERM2_PS: vpermi2ps, or two vpermps and a blend) per row. */
INLINE void x86_window_taps_c1(__global const pix_t *restrict src, const int W, const int wxlo,
                               const int wylo, const vi wdy, const vi wo,
                               vf *A0_0, vf *B0_0, vf *A1_0, vf *B1_0)
{
    typedef struct __attribute__((packed)) { float8 v; } f256_unaligned;
#define F8AT(p) (((__global const f256_unaligned *)(p))->v)
    __global const float *row = src + wylo * W + wxlo;
    const vi o1 = wo + 1;
#define ROWF(n, p) const float8 wl##n = F8AT(p), wh##n = F8AT((p) + 8);                        \
    const float8 ta##n = PERM2_PS(wl##n, wo, wh##n);                                           \
    const float8 tb##n = PERM2_PS(wl##n, o1, wh##n);
    ROWF(0, row) ROWF(1, row + W) ROWF(2, row + 2 * W)
#undef ROWF
#undef F8AT
    const vi down = wdy != 0;
    *A0_0 = down ? ta1 : ta0;
    *B0_0 = down ? tb1 : tb0;
    *A1_0 = down ? ta2 : ta1;
    *B1_0 = down ? tb2 : tb1;
}
#define X86_WINDOW_TAPS_C1 1
#endif
#if CHANNELS == 1 && ((DTYPE == 1 && defined(ROW_PSHUFB)) || (DTYPE == 2 && defined(ROW_VPERM2)))
/* uint16 grey (SSSE3) and float32 grey (AVX2): the short windows.  Where
 * every lane's pair lies within 7 pixels of the first lane's (wo <= 7: the
 * usual case, the source sampled at a scale of at most about one), tap a of
 * the 8 lanes comes from the 8 pixels of each row from the first lane's
 * pixel and tap b from the 8 pixels one further on: two loads and two
 * shuffles (pshufb) or permutes (vpermps) per row, where the 16-pixel
 * windows above take four shuffles and two ORs, or four permutes and two
 * blends.  Needs 9 pixels of the row.  The same taps, so the same bytes. */
INLINE void x86_short_taps_c1(__global const pix_t *restrict src, const int W, const int wxlo,
                              const int wylo, const vi wdy, const vi wo,
                              vf *A0_0, vf *B0_0, vf *A1_0, vf *B1_0)
{
    __global const pix_t *row = src + wylo * W + wxlo;
#if DTYPE == 1
    /* bytes 2 wo and 2 wo + 1 of lane j's pixel, lane by lane */
    const uchar8 b2 = convert_uchar8(2 * wo);
    const uchar16 ia = (uchar16)(b2, b2 + (uchar8)(1)).s08192a3b4c5d6e7f;
#define ROWS(n, p) const ushort8 ta##n = as_ushort8(PSHUFB(W16AT(p), ia));                    \
                   const ushort8 tb##n = as_ushort8(PSHUFB(W16AT((p) + 1), ia));
    const short8 down = convert_short8(wdy != 0);
#define TAP(t) TO_F(convert_int8(t))
#else
    typedef struct __attribute__((packed)) { float8 v; } f256_unaligned;
#define ROWS(n, p) const float8 ta##n = __builtin_ia32_permvarsf256(                           \
                       ((__global const f256_unaligned *)(p))->v, wo);                         \
                   const float8 tb##n = __builtin_ia32_permvarsf256(                           \
                       ((__global const f256_unaligned *)((p) + 1))->v, wo);
    const vi down = wdy != 0;
#define TAP(t) (t)
#endif
    ROWS(0, row) ROWS(1, row + W) ROWS(2, row + 2 * W)
#undef ROWS
    *A0_0 = TAP(down ? ta1 : ta0);
    *B0_0 = TAP(down ? tb1 : tb0);
    *A1_0 = TAP(down ? ta2 : ta1);
    *B1_0 = TAP(down ? tb2 : tb1);
#undef TAP
}
#define X86_SHORT_WINDOW 1
#endif
#if defined(X86_GATHER) && defined(X86_WINDOW_TAPS_C1)
/* The taps of 8 interior one-channel lanes the row windows miss (framed to fit,
 * a wide lens's rows slant across the 8 lanes, or the source is magnified): AVX2
 * gathers instead of one load per lane and tap.  uint8: one 32-bit word per lane
 * and row from the pair's first byte (taps a, b its low two bytes), where every
 * lane's bottom word lies inside the frame (it reads two bytes past the pair;
 * else 0: the per-lane loads); uint16: one 32-bit word per lane and row, the pair
 * exactly.  The same values as the per-lane loads.  (The gathers take plain
 * pointers: on the CPU device every address space is the process's memory.)
 * Measured on Zen 3 (kernel, same process, framed to fit: a 122-degree lens, a
 * 190-degree fisheye, the suite's Kannala-Brandt and wide lenses): uint8 and uint16
 * grey 1.03-1.06x; float32
 * grey, one gather per tap or one 64-bit word per lane and row, 0.88-0.99x, so it
 * has none (its pair loads below).  -DNO_GATHER: the per-lane loads. */
#if (defined(__znver1__) || defined(__znver2__) || defined(SCALAR_TAPS)) && !defined(GATHER_TAPS)
/* AMD Zen 1 and Zen 2, whose vpgatherdd is microcoded (about 16 cycles a gather on this
 * Zen 2, 4 chains): each lane's pair of taps per row by one 2-byte (uint8) or 4-byte
 * (uint16) load instead (cx <= W - 2 at interior lanes, so inside the frame), the
 * pairs split by shuffles.  The same values.  Measured on Zen 2 (kernel, same process,
 * against the gathers): framed to fit (window shares 0.13-0.35) uint8 grey 1.06-1.08x,
 * uint16 1.04-1.07x; where most groups fit 1.01-1.03x.  Other CPUs keep vpgatherdd
 * (1.03-1.06x the per-lane loads on Zen 3).  -DSCALAR_TAPS / -DGATHER_TAPS force one
 * or the other. */
#define X86_SCALAR_TAPS 1
#endif
#if DTYPE == 0 && !defined(X86_SCALAR_TAPS)
/* whether the gathers apply to interior lanes at columns cx, rows y0: every lane's
 * bottom word inside the frame */
#define X86_GATHER_OK(cx, y0) ALL_LANES((y0) * W + (cx) + W <= W * H - 4)
#else
#define X86_GATHER_OK(cx, y0) 1
#endif
INLINE void x86_gather_loads_c1(__global const pix_t *restrict src, const int W,
                                const vi cx, const vi y0,
                                vf *A0_0, vf *B0_0, vf *A1_0, vf *B1_0)
{
    const vi I0 = y0 * W + cx, I1 = I0 + W;
    const int *p = (const int *)(size_t)src;
#if defined(X86_SCALAR_TAPS)
#if DTYPE == 0
    typedef struct __attribute__((packed)) { ushort v; } word_t;      /* a uint8 pair */
    typedef uchar16 taps_t;
#define SCALAR_WORDS(...) as_uchar16((ushort8)(__VA_ARGS__))
#else
    typedef struct __attribute__((packed, aligned(2))) { uint v; } word_t;   /* uint16 */
    typedef ushort16 taps_t;
#define SCALAR_WORDS(...) as_ushort16((uint8)(__VA_ARGS__))
#endif
#define SCALAR_T(I, i) (((__global const word_t *)(src + LANE(I, i)))->v)
#define SCALAR_ROW(I) SCALAR_WORDS(SCALAR_T(I, 0), SCALAR_T(I, 1), SCALAR_T(I, 2), SCALAR_T(I, 3), \
                                   SCALAR_T(I, 4), SCALAR_T(I, 5), SCALAR_T(I, 6), SCALAR_T(I, 7))
    const taps_t r0 = SCALAR_ROW(I0), r1 = SCALAR_ROW(I1);
#undef SCALAR_ROW
#undef SCALAR_T
#undef SCALAR_WORDS
    *A0_0 = TO_F(convert_int8(r0.even)); *B0_0 = TO_F(convert_int8(r0.odd));
    *A1_0 = TO_F(convert_int8(r1.even)); *B1_0 = TO_F(convert_int8(r1.odd));
    (void)p;
#elif DTYPE == 0
    const vi P0 = __builtin_ia32_gatherd_d256((vi)(0), p, I0, (vi)(-1), 1);
    const vi P1 = __builtin_ia32_gatherd_d256((vi)(0), p, I1, (vi)(-1), 1);
    *A0_0 = TO_F(P0 & 0xFF); *B0_0 = TO_F((P0 >> 8) & 0xFF);
    *A1_0 = TO_F(P1 & 0xFF); *B1_0 = TO_F((P1 >> 8) & 0xFF);
#else
    const vi P0 = __builtin_ia32_gatherd_d256((vi)(0), p, I0, (vi)(-1), 2);
    const vi P1 = __builtin_ia32_gatherd_d256((vi)(0), p, I1, (vi)(-1), 2);
    *A0_0 = TO_F(P0 & 0xFFFF); *B0_0 = TO_F(as_int8(as_uint8(P0) >> 16));
    *A1_0 = TO_F(P1 & 0xFFFF); *B1_0 = TO_F(as_int8(as_uint8(P1) >> 16));
#endif
}
INLINE int x86_gather_taps_c1(__global const pix_t *restrict src, const int W, const int H,
                              const vi cx, const vi y0,
                              vf *A0_0, vf *B0_0, vf *A1_0, vf *B1_0)
{
    if (!X86_GATHER_OK(cx, y0))
        return 0;
    x86_gather_loads_c1(src, W, cx, y0, A0_0, B0_0, A1_0, B1_0);
    return 1;
}
#define X86_GATHER_TAPS 1
#endif
#if DTYPE == 2 && CHANNELS == 1 && VW == 8 && defined(X86_WINDOW_TAPS_C1) && !defined(NO_GATHER)
/* float32 grey: the taps of interior lanes the row windows miss as one 8-byte load
 * of each lane's pair per row (cx <= W - 2 there), the pairs split into taps a and b
 * by shuffles, instead of one 4-byte load and lane insert per tap (the portable
 * loads); float32 has no gathers (vgatherdps measured slower).  The same values.
 * Measured on Zen 2 (kernel, same process, one group at a time): 1.05-1.11x framed to
 * fit (a real 190-degree fisheye, the suite's wide and Kannala-Brandt lenses); with
 * the pairs (X86_GATHER_PAIR) see there.  -DNO_GATHER: the portable loads. */
INLINE void x86_pairload_taps_c1(__global const pix_t *restrict src, const int W,
                                 const vi cx, const vi y0,
                                 vf *A0_0, vf *B0_0, vf *A1_0, vf *B1_0)
{
    typedef struct __attribute__((packed, aligned(4))) { float2 v; } f64_unaligned;
    const vi I0 = y0 * W + cx;
#define P2(i) (((__global const f64_unaligned *)(src + LANE(I0, i)))->v)
#define Q2(i) (((__global const f64_unaligned *)(src + LANE(I0, i) + W))->v)
    const float16 r0 = (float16)(P2(0), P2(1), P2(2), P2(3), P2(4), P2(5), P2(6), P2(7));
    const float16 r1 = (float16)(Q2(0), Q2(1), Q2(2), Q2(3), Q2(4), Q2(5), Q2(6), Q2(7));
#undef P2
#undef Q2
    *A0_0 = r0.even; *B0_0 = r0.odd;
    *A1_0 = r1.even; *B1_0 = r1.odd;
}
#define X86_PAIRLOAD_TAPS 1
#endif
#ifdef X86_WINDOW_TAPS_C1
/* one-channel interior lanes: the row window's test, then its taps (0: the
 * gathers where they apply, else the per-lane loads) */
INLINE int x86_taps_c1(__global const pix_t *restrict src, const int W, const int H,
                       const int interior, const vi cx, const vi y0,
                       vf *A0_0, vf *B0_0, vf *A1_0, vf *B1_0)
{
    ROW_WINDOW_VARS_K()
    PREFETCH_AHEAD(wxlo, wylo, W);
#if defined(GATHER_FIRST) && (defined(X86_GATHER_TAPS) || defined(X86_PAIRLOAD_TAPS))
    /* -DGATHER_FIRST: the gathers before the row windows, whose tests (lane extracts,
     * compares and a branch the slanted rows of a frame framed to fit mispredict) cost
     * about what they save where few groups fit.  The same taps, so the same bytes.
     * Measured on Zen 2 (kernel, same process, 1280x960 unless named): uint16 grey
     * 0.99-1.11x (11 cases, framed `same` and to fit: windows of 32 bytes take four
     * shuffles and two ORs a row); uint8 grey framed to fit 1.10x (the wide lens,
     * window share 0.31), 1.05x (Kannala-Brandt, 0.13), 0.99x (a 122-degree lens at
     * 640x480, 0.12), framed `same` (shares 0.92-1.0) 0.98-1.02x.  The engine builds it
     * for uint8 and uint16 grey below WINDOWS_FIRST_MIN_SHARE (where x86_pair takes it
     * too: X86_GATHER_PAIR), and for uint16 grey without the group pairs.  float32
     * grey: its pair loads (x86_pairload_taps_c1) the same way. */
#ifdef X86_GATHER_TAPS
    if (interior && x86_gather_taps_c1(src, W, H, cx, y0, A0_0, B0_0, A1_0, B1_0))
        return 1;
#else
    if (interior) {
        x86_pairload_taps_c1(src, W, cx, y0, A0_0, B0_0, A1_0, B1_0);
        return 1;
    }
#endif
#define X86_GATHER_FIRST 1
#endif
#ifdef X86_SHORT_WINDOW
    if (ROW_WINDOW_FITS_K(, 7u, 9)) {
        x86_short_taps_c1(src, W, wxlo, wylo, wdy, wo, A0_0, B0_0, A1_0, B1_0);
        return 1;
    }
#endif
    if (!ROW_WINDOW_FITS_K(, 14u, 16)) {
#ifdef X86_GATHER_TAPS
        return interior && x86_gather_taps_c1(src, W, H, cx, y0, A0_0, B0_0, A1_0, B1_0);
#elif defined(X86_PAIRLOAD_TAPS)
        if (!interior)
            return 0;
        x86_pairload_taps_c1(src, W, cx, y0, A0_0, B0_0, A1_0, B1_0);
        return 1;
#else
        return 0;
#endif
    }
    x86_window_taps_c1(src, W, wxlo, wylo, wdy, wo, A0_0, B0_0, A1_0, B1_0);
    return 1;
}
#define SAMPLER_TAPS_C1 x86_taps_c1
#endif

#if CHANNELS == 1 && DTYPE == 0 && defined(SAMPLER_TAPS_C1) && defined(__AVX2__) && \
    !defined(__AVX512F__) && !defined(NO_INTERIOR_ROUND)
/* uint8 grey, AVX2: interior lanes whose row windows apply, sampled
 * and stored here so that the result is rounded without SAT_ROUND's clamp,
 * which cannot bind there (as in x86/sample16.cl): the taps are integers in
 * [0, MAXV] whose differences are exact in float32, the weights lie in
 * [0, 1), and each lerp a + w (b - a), rounded once or twice, stays within
 * [min(a, b), max(a, b)] up to the rounding of (b - a), so the value lies in
 * [0, MAXV] but for a rounding error far below 0.5; + 0.5 and truncation is
 * then exactly what the clamped form gives.  The same float operations as
 * sample_store's otherwise (one vector store: unaligned stores are legal on
 * x86 and write the same bytes as the per-lane ones).  Measured on uint16 too:
 * no faster there. */
INLINE int x86_interior_c1(__global const pix_t *restrict src, __global pix_t *restrict q,
                           const int W, const int H, const int interior,
                           const vi cx, const vi y0, const vf wx, const vf wy)
{
    vf a0, b0, a1, b1;
    if (!x86_taps_c1(src, W, H, interior, cx, y0, &a0, &b0, &a1, &b1))
        return 0;
    const vf top = a0 + wx * (b0 - a0);
    const vf bot = a1 + wx * (b1 - a1);
    const vf val = top + wy * (bot - top);
    const vf r = val + 0.5f;
    ((__global vpix_u *)q)->v = TO_PIX(r);
    return 1;
}
#define SAMPLER_INTERIOR x86_interior_c1
#define X86_INTERIOR_ROUND 1
#endif

#if CHANNELS == 4 && DTYPE == 0 && VW == 8 && defined(__AVX2__) && !defined(__AVX512F__) && \
    !defined(NO_INTERIOR_ROUND)
/* uint8 RGBA, AVX2: the interior lanes of samplers/bilinear.cl's pixel-vector
 * form (the two pixels of a lane pair as one float8), the same float
 * operations, rounded without SAT_ROUND's clamp, which cannot bind there
 * (the argument of x86_interior_c1 above, per channel); one 8-byte store per
 * lane pair. */
INLINE int x86_interior_rgba(__global const pix_t *restrict src, __global pix_t *restrict q,
                             const int W, const int H, const int interior,
                             const vi cx, const vi y0, const vf wx, const vf wy)
{
    if (!interior)
        return 0;
    /* the bottom row's pairs at a scalar offset from the top row's (one index
     * taken out of the vector per lane, not two) */
    const vi I0 = (y0 * W + cx) * 4;
    const int rs = W * 4;
    PREFETCH_AHEAD(LANE(cx, 0) * 4, LANE(y0, 0), rs);
    PREFETCH_OUT(q, rs);
#define PIXPAIR(p) convert_float8((uchar8)(*(__global const uchar4 *)(p), \
                                           *(__global const uchar4 *)((p) + 4)))
#define LANE_PAIR(j, i0, i1)                                                            \
    int8 r##j;                                                                          \
    {                                                                                   \
        __global const pix_t *pa = src + LANE(I0, i0), *pb = src + LANE(I0, i1);        \
        float8 o;                                                                       \
        PIXEL_PAIR_LERP_AT(o, i0, i1, pa, pb, pa + rs, pb + rs)                         \
        r##j = convert_int8(o + 0.5f);                                                  \
    }
    LANE_PAIR(0, 0, 1) LANE_PAIR(1, 2, 3) LANE_PAIR(2, 4, 5) LANE_PAIR(3, 6, 7)
#undef LANE_PAIR
#undef PIXPAIR
    /* the four pairs' 32 values (each in [0, 255]: no saturation binds) to bytes
     * at once: two packssdw and a packuswb, which work within 128-bit halves and
     * leave the pixels in the order 0 2 4 6 | 1 3 5 7, and a vpermd back; one
     * 32-byte store (where four 8-byte conversions and stores took 20 instructions) */
#if defined(__has_builtin) && __has_builtin(__builtin_ia32_packssdw256) && \
    __has_builtin(__builtin_ia32_packuswb256) && __has_builtin(__builtin_ia32_permvarsi256)
    typedef int v8i __attribute__((vector_size(32)));
    typedef short v16s __attribute__((vector_size(32)));
    typedef char v32c __attribute__((vector_size(32)));
    typedef struct __attribute__((packed)) { int8 v; } i256_store;
    const v16s p01 = __builtin_ia32_packssdw256((v8i)r0, (v8i)r1);
    const v16s p23 = __builtin_ia32_packssdw256((v8i)r2, (v8i)r3);
    const v32c b = __builtin_ia32_packuswb256(p01, p23);
    ((__global i256_store *)q)->v = __builtin_ia32_permvarsi256(as_int8((v8i)b), (int8)(0, 4, 1, 5, 2, 6, 3, 7));
#else
    typedef struct __attribute__((packed)) { uchar8 v; } u64_store;
    ((__global u64_store *)q)->v = convert_uchar8(r0);
    ((__global u64_store *)(q + 8))->v = convert_uchar8(r1);
    ((__global u64_store *)(q + 16))->v = convert_uchar8(r2);
    ((__global u64_store *)(q + 24))->v = convert_uchar8(r3);
#endif
    return 1;
}
#define SAMPLER_INTERIOR x86_interior_rgba
#define X86_INTERIOR_ROUND 1
#endif

#if DTYPE == 0 && CHANNELS == 3 && defined(ROW_PSHUFB)
/* uint8 RGB: as the gray8 windows, 32 bytes (two 16-byte loads) of each of
 * three rows from the first lane's pixel; for each channel one 16-byte
 * result (tap a of the 8 lanes | tap b) from two shuffles, one per half (an
 * index with its high bit set gives 0 in pshufb).  Needs every lane's pair
 * within 8 pixels of the first's (its last byte 3 * 8 + 5 < 32), and 11
 * pixels (33 bytes) of the row. */
INLINE int x86_taps_c3(__global const pix_t *restrict src, const int W, const int H,
                       const int interior, const vi cx, const vi y0,
                       vf *A0_0, vf *B0_0, vf *A1_0, vf *B1_0,
                       vf *A0_1, vf *B0_1, vf *A1_1, vf *B1_1,
                       vf *A0_2, vf *B0_2, vf *A1_2, vf *B1_2)
{
    ROW_WINDOW(8u, 11);
    PREFETCH_AHEAD(wxlo * 3, wylo, 3 * W);
    if (!window)
        return 0;
    const uchar8 b3 = convert_uchar8(3 * wo);
    const uchar16 i0 = (uchar16)(b3, b3 + (uchar8)(3));
    const uchar16 i1 = i0 + (uchar16)(1), i2 = i0 + (uchar16)(2);
    HALVES(i0, l0, h0) HALVES(i1, l1, h1) HALVES(i2, l2, h2)
    __global const pix_t *row = src + (wylo * W + wxlo) * 3;
#define ROW3(n, p) const uchar16 wl##n = W16AT(p), wh##n = W16AT((p) + 16);                    \
    const uchar16 rw##n##c0 = PSHUFB(wl##n, l0) | PSHUFB(wh##n, h0);                           \
    const uchar16 rw##n##c1 = PSHUFB(wl##n, l1) | PSHUFB(wh##n, h1);                           \
    const uchar16 rw##n##c2 = PSHUFB(wl##n, l2) | PSHUFB(wh##n, h2);
    ROW3(0, row) ROW3(1, row + 3 * W) ROW3(2, row + 6 * W)
#undef ROW3
    const char16 down = as_char16((uchar16)(convert_uchar8(wdy != 0),
                                            convert_uchar8(wdy != 0)));
#define TAPS(c) { const uchar16 t = down ? rw1c##c : rw0c##c, u = down ? rw2c##c : rw1c##c; \
                  *A0_##c = TO_F(convert_int8(t.lo)); *B0_##c = TO_F(convert_int8(t.hi));          \
                  *A1_##c = TO_F(convert_int8(u.lo)); *B1_##c = TO_F(convert_int8(u.hi)); }
    TAPS(0) TAPS(1) TAPS(2)
#undef TAPS
    return 1;
}
#define SAMPLER_TAPS_C3 x86_taps_c3
#endif

#if DTYPE == 0 && CHANNELS == 4 && defined(ROW_VPERMI2) && defined(__AVX512F__)
/* uint8 RGBA, AVX-512: each RGBA pixel is one 32-bit int; 16 of them (two
 * 32-byte loads) per row for three rows from the first lane's pixel, every
 * lane's pair within 14 pixels of it; tap a and tap b of the 8 lanes are one
 * two-source permute (vpermi2d) each per row.  Then Eq 2-2 in pixel-vector
 * form, four interleaved RGBA pixels per float16 (one zmm), the weights
 * repeated per channel: no channel split, and the result is already
 * interleaved (two 16-byte stores).  The same float operations per value as
 * the portable path, so the same bytes. */
INLINE int x86_interior_rgba(__global const pix_t *restrict src, __global pix_t *restrict q,
                             const int W, const int H, const int interior,
                             const vi cx, const vi y0, const vf wx, const vf wy)
{
    ROW_WINDOW(14u, 16);
    if (!window)
        return 0;
    typedef struct __attribute__((packed)) { int8 v; } i256_unaligned;
#define I8AT(p) (((__global const i256_unaligned *)(p))->v)
    __global const int *wrow = (__global const int *)(src + (wylo * W + wxlo) * 4);
    const vi wo1 = wo + 1;
#define ROWI(n, p) const vi wl##n = I8AT(p), wh##n = I8AT((p) + 8);                           \
    const vi ta##n = __builtin_ia32_vpermi2vard256(wl##n, wo, wh##n);                         \
    const vi tb##n = __builtin_ia32_vpermi2vard256(wl##n, wo1, wh##n);
    ROWI(0, wrow) ROWI(1, wrow + W) ROWI(2, wrow + 2 * W)
#undef ROWI
#undef I8AT
    const vi down = wdy != 0;
    const vi X0 = select(ta0, ta1, down), Y0 = select(tb0, tb1, down);
    const vi X1 = select(ta1, ta2, down), Y1 = select(tb1, tb2, down);
#define WIDE_HALF(half, wsel)                                                               \
    {                                                                                       \
        const float16 a0 = convert_float16(as_uchar16(X0.half)), b0 = convert_float16(as_uchar16(Y0.half)); \
        const float16 a1 = convert_float16(as_uchar16(X1.half)), b1 = convert_float16(as_uchar16(Y1.half)); \
        const float16 wx16 = wx.wsel, wy16 = wy.wsel;                                      \
        const float16 top = a0 + wx16 * (b0 - a0), bot = a1 + wx16 * (b1 - a1);           \
        const float16 r = top + wy16 * (bot - top) + 0.5f;                                  \
        typedef struct __attribute__((packed)) { uchar16 v; } u128_store;                   \
        ((__global u128_store *)(q + (wsel##_OFF)))->v =                                    \
            convert_uchar16(r < 0.0f ? 0.0f : (r > MAXV ? MAXV : r));                       \
    }
#define s0000111122223333_OFF 0
#define s4444555566667777_OFF 16
    WIDE_HALF(lo, s0000111122223333)
    WIDE_HALF(hi, s4444555566667777)
#undef WIDE_HALF
#undef s0000111122223333_OFF
#undef s4444555566667777_OFF
    return 1;
}
#define SAMPLER_INTERIOR x86_interior_rgba
#endif

#if DTYPE == 0 && VW == 8 && CHANNELS == 4 && defined(ROW_PSHUFB)
/* uint8 RGBA: the 32 interleaved bytes from R | G and B | A by two shuffles
 * each, two 16-byte stores */
INLINE void x86_store_c4(__global pix_t *restrict q, const vpix R, const vpix G, const vpix B,
                         const vpix A)
{
    const uchar16 rg = (uchar16)(R, G), ba = (uchar16)(B, A);
    const uchar16 i0 = (uchar16)(0, 8, 128, 128, 1, 9, 128, 128, 2, 10, 128, 128, 3, 11, 128, 128);
    const uchar16 i1 = (uchar16)(128, 128, 0, 8, 128, 128, 1, 9, 128, 128, 2, 10, 128, 128, 3, 11);
    const uchar16 four = (uchar16)(4);
    typedef struct __attribute__((packed)) { uchar16 v; } u128_store;
    ((__global u128_store *)q)->v = PSHUFB(rg, i0) | PSHUFB(ba, i1);
    ((__global u128_store *)(q + 16))->v = PSHUFB(rg, i0 + (i0 < (uchar16)(128) ? four : (uchar16)(0))) |
                                           PSHUFB(ba, i1 + (i1 < (uchar16)(128) ? four : (uchar16)(0)));
}
#define SAMPLER_STORE_C4 x86_store_c4
#endif

#if DTYPE == 0 && VW == 8 && CHANNELS == 3 && defined(ROW_PSHUFB)
/* uint8 RGB: the 24 interleaved bytes from R | G and B by two shuffles each
 * (0x80: a zero byte), one 16-byte and one 8-byte store */
INLINE void x86_store_c3(__global pix_t *restrict q, const vpix R, const vpix G, const vpix B)
{
    const uchar16 rg = (uchar16)(R, G), bb = (uchar16)(B, B);
    const uchar16 o0 = PSHUFB(rg, ((uchar16)(0, 8, 128, 1, 9, 128, 2, 10, 128, 3, 11, 128, 4, 12, 128, 5))) |
                       PSHUFB(bb, ((uchar16)(128, 128, 0, 128, 128, 1, 128, 128, 2, 128, 128, 3, 128, 128, 4, 128)));
    const uchar16 o1 = PSHUFB(rg, ((uchar16)(13, 128, 6, 14, 128, 7, 15, 128, 128, 128, 128, 128, 128, 128, 128, 128))) |
                       PSHUFB(bb, ((uchar16)(128, 5, 128, 128, 6, 128, 128, 7, 128, 128, 128, 128, 128, 128, 128, 128)));
    typedef struct __attribute__((packed)) { uchar16 v; } u128_store;
    typedef struct __attribute__((packed)) { uchar8 v; } u64_store;
    ((__global u128_store *)q)->v = o0;
    ((__global u64_store *)(q + 16))->v = o1.lo;
}
#define SAMPLER_STORE_C3 x86_store_c3
#endif

/* Group pairs: SAMPLER_PAIR (entry.cl) samples and stores two groups of 8
 * interior lanes at once, each exactly as sample_store's interior path does
 * (the same floor, weights, window test, taps and float operations, so the
 * same bytes), but with both groups' window tests first and both groups'
 * loads and arithmetic in one basic block, so that the compiler interleaves
 * the two dependency chains.  Measured on AVX2 (Zen 3, gray8): 1.12-1.20x
 * the kernel that samples one group after the other, which is bound by
 * those chains' latency, not by loads or instruction count.  0: a window
 * does not apply; the caller samples each group on its own.  CW 8 with a
 * floor instruction only; -DNO_GROUP_PAIRS: one group at a time. */
#if VW == 8 && defined(FLOOR_VF) && !defined(NO_GROUP_PAIRS) && \
    ((CHANNELS == 1 && defined(SAMPLER_TAPS_C1)) || \
     (CHANNELS == 4 && DTYPE == 0 && defined(X86_INTERIOR_ROUND)))
/* sample_store's interior floor, weights, columns and rows, and the store
 * address, for group k (u##k, ug##k, bx##k, by##k) */
#define PAIR_PREP(k)                                                                        \
    const vf flx##k = FLOOR_VF(bx##k), fly##k = FLOOR_VF(by##k);                            \
    const vf wx##k = bx##k - flx##k, wy##k = by##k - fly##k;                                \
    const vi cx##k = u##k + TO_I(flx##k), y0##k = v + TO_I(fly##k);                         \
    __global pix_t *q##k = dst + (v * W + ug##k) * CHANNELS;
#if CHANNELS == 1
/* the value sample_store stores: rounded without the clamp where
 * x86_interior_c1 does (uint8, AVX2), else CONVERT_OUT */
#ifdef X86_INTERIOR_ROUND
#define PAIR_OUT(val) TO_PIX((val) + 0.5f)
#else
#define PAIR_OUT(val) CONVERT_OUT(val)
#endif
#define PAIR_LERP(k, taps)                                                                  \
    {                                                                                       \
        vf a0, b0, a1, b1;                                                                  \
        taps(src, W, wxlo##k, wylo##k, wdy##k, wo##k, &a0, &b0, &a1, &b1);                 \
        const vf top = a0 + wx##k * (b0 - a0);                                              \
        const vf bot = a1 + wx##k * (b1 - a1);                                              \
        ((__global vpix_u *)q##k)->v = PAIR_OUT(top + wy##k * (bot - top));                 \
    }
#if defined(X86_GATHER_TAPS)
#define X86_PAIR_LOADS x86_gather_loads_c1
#define X86_PAIR_OK X86_GATHER_OK
#elif defined(X86_PAIRLOAD_TAPS)
#define X86_PAIR_LOADS x86_pairload_taps_c1
#define X86_PAIR_OK(cx, y0) 1
#endif
#if defined(X86_PAIR_LOADS) && !defined(NO_GATHER_PAIRS)
/* The gathered pairs: both groups' taps by the gathers (uint8 and uint16 grey,
 * x86_gather_loads_c1) or the pair loads (float32 grey, x86_pairload_taps_c1), their
 * lerps and stores in one block, where every lane of both groups can gather (uint8:
 * its words inside the frame); else 0 and each group on its own.  With -DGATHER_FIRST
 * before the windows' tests, else where a pair misses the windows.  The same taps
 * and float operations as one group at a time, so the same bytes.  Measured on Zen 2
 * (kernel, same process, 1280x960 unless named): framed to fit, where a third or
 * fewer of the groups fit a window (the suite's wide lens with the conic, zero- and
 * first-order gains; real 122-degree and two fisheye lenses at their own sizes,
 * 640x480 to 640x720), 1.08-1.24x the kernel without the pairs; where most fit
 * (framed `same`), 0.98-1.03x, and 1.02-1.07x on the division lens framed to fit
 * (share 0.81).  float32 grey, against the per-lane loads without the pairs: framed to
 * fit (shares 0.13-0.35), the pair loads first 1.23-1.38x (the windows first
 * 1.23-1.24x); framed `same` (0.92-1.0) and the division lens framed to fit (0.81),
 * 1.04-1.11x.  -DNO_GATHER_PAIRS: none. */
#define X86_GATHER_PAIR                                                                  \
    if (X86_PAIR_OK(cx0, y00) & X86_PAIR_OK(cx1, y01)) {                                 \
        vf a00, b00, a10, b10, a01, b01, a11, b11;                                       \
        X86_PAIR_LOADS(src, W, cx0, y00, &a00, &b00, &a10, &b10);                        \
        X86_PAIR_LOADS(src, W, cx1, y01, &a01, &b01, &a11, &b11);                        \
        const vf top0 = a00 + wx0 * (b00 - a00), bot0 = a10 + wx0 * (b10 - a10);         \
        const vf top1 = a01 + wx1 * (b01 - a01), bot1 = a11 + wx1 * (b11 - a11);         \
        ((__global vpix_u *)q0)->v = PAIR_OUT(top0 + wy0 * (bot0 - top0));               \
        ((__global vpix_u *)q1)->v = PAIR_OUT(top1 + wy1 * (bot1 - top1));               \
        return 1;                                                                        \
    }
#endif
INLINE int x86_pair(__global const pix_t *restrict src, __global pix_t *restrict dst,
                    const int W, const int H, const int v,
                    const vi u0, const int ug0, const vf bx0, const vf by0,
                    const vi u1, const int ug1, const vf bx1, const vf by1)
{
    const int interior = 1;
    PAIR_PREP(0) PAIR_PREP(1)
    ROW_WINDOW_VARS_K(0)
    ROW_WINDOW_VARS_K(1)
    PREFETCH_AHEAD(wxlo0, wylo0, W);
    PREFETCH_AHEAD(wxlo1, wylo1, W);
    PREFETCH_OUT(q0, W);
#if DTYPE == 2
    PREFETCH_OUT(q1, W);
#endif
#if defined(X86_GATHER_PAIR) && defined(GATHER_FIRST)
    X86_GATHER_PAIR
#endif
#ifdef X86_SHORT_WINDOW
    if (ROW_WINDOW_FITS_K(0, 7u, 9) & ROW_WINDOW_FITS_K(1, 7u, 9)) {
        PAIR_LERP(0, x86_short_taps_c1) PAIR_LERP(1, x86_short_taps_c1)
        return 1;
    }
#endif
    if (ROW_WINDOW_FITS_K(0, 14u, 16) & ROW_WINDOW_FITS_K(1, 14u, 16)) {
        PAIR_LERP(0, x86_window_taps_c1) PAIR_LERP(1, x86_window_taps_c1)
        return 1;
    }
#if defined(X86_GATHER_PAIR) && !defined(GATHER_FIRST)
    X86_GATHER_PAIR
#endif
    return 0;
}
#undef PAIR_LERP
#else
/* uint8 RGBA, AVX2: x86_interior_rgba (no window test) on both groups */
INLINE int x86_pair(__global const pix_t *restrict src, __global pix_t *restrict dst,
                    const int W, const int H, const int v,
                    const vi u0, const int ug0, const vf bx0, const vf by0,
                    const vi u1, const int ug1, const vf bx1, const vf by1)
{
    PAIR_PREP(0) PAIR_PREP(1)
    x86_interior_rgba(src, q0, W, H, 1, cx0, y00, wx0, wy0);
    x86_interior_rgba(src, q1, W, H, 1, cx1, y01, wx1, wy1);
    return 1;
}
#endif
#undef PAIR_PREP
#define SAMPLER_PAIR x86_pair
#endif
