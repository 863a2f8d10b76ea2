/* The entry points: undistort_<dt>_c<ch> (one image) and maps (the source
 * positions it samples).  Hook point (README.md):
 *   SAMPLER_WIDE(src, dst, W, H, u, v, ub, bx, by) -> int
 *       where the coordinate function has 16 lanes (CW 16), sample and store
 *       all 16 pixels; 0: the 8-lane sampler does, one half at a time
 *       (x86/sample16.cl) */

/* Work items past the edge (the global size is rounded up to whole
 * work-groups) redo the last pixels of the row / the last row and store the
 * same values: no branches. */
#ifdef LATTICE_2D
/* LATTICE_BLOCKS blocks of LATTICE_ROWS rows per work item (lattice.cl): the
 * block's first row vt (vtc: clamped to the frame) and the next block's vb
 * carry the lattice; v is set per row in COORDINATE_GROUPS, and vt, vtc, vb
 * per block */
#ifndef LATTICE_BLOCKS
#define LATTICE_BLOCKS 1
#endif
#define ROW_AND_COLUMNS                                         \
    int vt = (int)get_global_id(1) * (LATTICE_ROWS * LATTICE_BLOCKS); \
    int vtc = vt < H ? vt : H - 1;                              \
    int vb = vt + LATTICE_ROWS < H - 1 ? vt + LATTICE_ROWS : H - 1; \
    const int ub0 = (int)get_global_id(0) * PPW;                \
    const int ub = ub0 > W - PPW ? W - PPW : ub0
#else
#define ROW_AND_COLUMNS                                         \
    const int v0 = get_global_id(1);                            \
    const int v = v0 < H ? v0 : H - 1;                          \
    const int ub0 = (int)get_global_id(0) * PPW;                \
    const int ub = ub0 > W - PPW ? W - PPW : ub0
#endif

/* VW pixels from column ub at offsets (bx, by): the common case first, every
 * lane's taps inside (the sampler's SAMPLER_INTERIOR_TEST); then, with the
 * constant border, every lane's taps outside (SAMPLER_OUTSIDE_TEST, where the
 * sampler defines it: the border value, stored without sampling; the frame
 * a wide or fisheye lens leaves outside its source) */
#ifdef SAMPLER_OUTSIDE_TEST
#define SAMPLE_OUTSIDE(uu, ubb, bxx, byy)                                                    \
        else if (border == 0 && ALL_LANES(SAMPLER_OUTSIDE_TEST(uu, bxx, byy)))              \
            store_border(dst, W, v, ubb, border_value);
#else
#define SAMPLE_OUTSIDE(uu, ubb, bxx, byy)
#endif
#define SAMPLE_VW(uu, ubb, bxx, byy)                                                         \
    {                                                                                        \
        const vi in = SAMPLER_INTERIOR_TEST(uu, bxx, byy);                                   \
        if (ALL_LANES(in))                                                                   \
            sample_store(src, dst, W, H, border, border_value, uu, v, ubb, bxx, byy, 1);     \
        SAMPLE_OUTSIDE(uu, ubb, bxx, byy)                                                    \
        else                                                                                 \
            sample_store(src, dst, W, H, border, border_value, uu, v, ubb, bxx, byy, 0);     \
    }

/* CW pixels from column ug of row v, at offsets (bx, by) */
#if CW == VW
#define SAMPLE_CW(u, ug, bx, by) SAMPLE_VW(u, ug, bx, by)
#else
#ifdef SAMPLER_WIDE
#define SAMPLE16(u, ug, bx, by) if (!SAMPLER_WIDE(src, dst, W, H, u, v, ug, bx, by))
#else
#define SAMPLE16(u, ug, bx, by)
#endif
#define SAMPLE_CW(u, ug, bx, by)                                                             \
    SAMPLE16(u, ug, bx, by)                                                                  \
    {                                                                                        \
        SAMPLE_VW((u).lo, ug, (bx).lo, (by).lo)                                              \
        SAMPLE_VW((u).hi, (ug) + VW, (bx).hi, (by).hi)                                       \
    }
#endif

/* The work item's PPW pixels, CW at a time: their source offsets (bx, by)
 * (per pixel, or with the Newton lattice), then PER_GROUP(u, ug, bx, by). */
#ifdef LATTICE_2D
/* block after block: the next block's top lattice is this block's bottom one
 * (the same row, vtc = vb), so only its bottom is computed (LATTICE_NEXT2) */
#define COORDINATE_GROUPS(PER_GROUP)                                                         \
    LATTICE_DECL2                                                                            \
    for (int b_ = 0;;) {                                                                     \
        KINK_BLOCK(PER_GROUP##_EXACT)                                                        \
        {                                                                                    \
            PER_GROUP##_SKIP                                                                 \
            for (int r_ = 0; r_ < LATTICE_ROWS; ++r_) {                                      \
                const int v = vt + r_ < H ? vt + r_ : H - 1;                                 \
                const float tr = vb > vtc ? (float)(v - vtc) / (float)(vb - vtc) : 0.0f;     \
                LATTICE_ROW_DECL                                                             \
                FOR_GROUPS(PER_GROUP##_LAT)                                                  \
            }                                                                                \
        }                                                                                    \
        if (++b_ == LATTICE_BLOCKS || vt + LATTICE_ROWS >= H)                                \
            break;                                                                           \
        vt += LATTICE_ROWS;                                                                  \
        vtc = vt;                                                                            \
        vb = vt + LATTICE_ROWS < H - 1 ? vt + LATTICE_ROWS : H - 1;                          \
        LATTICE_NEXT2                                                                        \
    }
#elif defined(LATTICE)
#define COORDINATE_GROUPS(PER_GROUP)                                                         \
    LATTICE_DECL                                                                             \
    FOR_GROUPS(PER_GROUP##_LAT)
#endif
/* PER_GROUP##_SKIP: at the top of each block of the row lattice, the image
 * kernels' skip of a block whose pixels all lie outside the image
 * (lattice.cl BLOCK_SKIP: stored as the constant border); the maps kernel
 * computes every position */
#if defined(LAT_BLOCK_OUT_DECL) && defined(SAMPLER_OUTSIDE_TEST)
#define BLOCKS_SKIPPED 1
#define SKIP_OUTSIDE_BLOCK                                                                   \
    LAT_BLOCK_OUT_DECL                                                                       \
    if (border == 0 && block_out_) {                                                         \
        for (int r_ = 0; r_ < LATTICE_ROWS; ++r_) {                                          \
            const int v = vt + r_ < H ? vt + r_ : H - 1;                                     \
            for (int k_ = 0; k_ < PPW; k_ += VW)                                             \
                store_border(dst, W, v, ub + k_, border_value);                              \
        }                                                                                    \
    } else
#else
#define SKIP_OUTSIDE_BLOCK
#endif
#define SAMPLE_CW_SKIP SKIP_OUTSIDE_BLOCK
/* the PPW pixels of row v from column ub, CW at a time, each with its own source offset */
#define PER_PIXEL_GROUPS(PER_GROUP)                                                          \
    for (int h_ = 0; h_ < PPW; h_ += CW) {                                                   \
        const int ug = ub + h_;                                                              \
        const ci u = ug + CLANES;                                                            \
        cf bx, by;                                                                           \
        source_offset(u, v, &bx, &by);                                                       \
        PER_GROUP(u, ug, bx, by)                                                             \
    }
/* KINK_BLOCK(PER_GROUP): at the top of each block of the row lattice, a block the
 * kink of a zero- or first-order gain crosses (lattice.cl LAT_KINK_DECL) takes
 * every pixel's own position (source_offset), PER_GROUP##_EXACT group by group:
 * the image kernels sample one group at a time, the maps kernel stores them */
#ifdef KINK_EXACT
#define KINK_BLOCK(PER_GROUP)                                                                \
    LAT_KINK_DECL                                                                            \
    if (kink_) {                                                                             \
        for (int r_ = 0; r_ < LATTICE_ROWS; ++r_) {                                          \
            const int v = vt + r_ < H ? vt + r_ : H - 1;                                     \
            PER_PIXEL_GROUPS(PER_GROUP)                                                      \
        }                                                                                    \
    } else
#else
#define KINK_BLOCK(PER_GROUP)
#endif
#define SAMPLE_CW_EXACT SAMPLE_CW
#define SAMPLE_PAIRS_EXACT SAMPLE_CW
#define STORE_CW_EXACT STORE_CW
#define SAMPLE_PAIRS_SKIP SKIP_OUTSIDE_BLOCK
#define STORE_CW_SKIP
#ifdef LATTICE
#define LAT_GROUP(g, PER_GROUP)                                                              \
    {                                                                                        \
        const int ug = ub + (g) * CW;                                                        \
        const ci u = ug + CLANES;                                                            \
        cf bx, by;                                                                           \
        GROUP_OFFSET(g, u, bx, by)                                                           \
        PER_GROUP(u, ug, bx, by)                                                             \
    }
#else
#define COORDINATE_GROUPS(PER_GROUP) PER_PIXEL_GROUPS(PER_GROUP)
#endif
#define SAMPLE_CW_LAT(g) LAT_GROUP(g, SAMPLE_CW)

/* Two groups of CW = VW pixels at once where the sampler has the pair hook
 * (x86/rows.cl: both groups' dependency chains interleaved): every lane of
 * both interior, and SAMPLER_PAIR did them; else each group on its own */
#if defined(SAMPLER_PAIR) && CW == VW && VW == 8 && PPW % (2 * VW) == 0 && \
    (PPW == 64 || !defined(LATTICE))
#define GROUP_PAIRS 1
#define SAMPLE_PAIR(u0, ug0, bx0, by0, u1, ug1, bx1, by1)                                   \
    {                                                                                        \
        const vi in0 = SAMPLER_INTERIOR_TEST(u0, bx0, by0);                                  \
        const vi in1 = SAMPLER_INTERIOR_TEST(u1, bx1, by1);                                  \
        if (!(ALL_LANES(in0 & in1) &&                                                        \
              SAMPLER_PAIR(src, dst, W, H, v, u0, ug0, bx0, by0, u1, ug1, bx1, by1))) {     \
            SAMPLE_VW(u0, ug0, bx0, by0)                                                     \
            SAMPLE_VW(u1, ug1, bx1, by1)                                                     \
        }                                                                                    \
    }
#ifdef LATTICE
/* FOR_GROUPS(M) names the 8 groups; the pairs are (0, 1) (2, 3) (4, 5) (6, 7) */
#define SAMPLE_PAIR_LAT(g0, g1)                                                              \
    {                                                                                        \
        const int ug0 = ub + (g0) * CW, ug1 = ub + (g1) * CW;                                \
        const ci u0 = ug0 + CLANES, u1 = ug1 + CLANES;                                       \
        cf bx0, by0, bx1, by1;                                                               \
        GROUP_OFFSET(g0, u0, bx0, by0)                                                       \
        GROUP_OFFSET(g1, u1, bx1, by1)                                                       \
        SAMPLE_PAIR(u0, ug0, bx0, by0, u1, ug1, bx1, by1)                                    \
    }
#define SAMPLE_PAIRS_LAT(g) SAMPLE_PAIRS_##g
#define SAMPLE_PAIRS_0 SAMPLE_PAIR_LAT(0, 1)
#define SAMPLE_PAIRS_1
#define SAMPLE_PAIRS_2 SAMPLE_PAIR_LAT(2, 3)
#define SAMPLE_PAIRS_3
#define SAMPLE_PAIRS_4 SAMPLE_PAIR_LAT(4, 5)
#define SAMPLE_PAIRS_5
#define SAMPLE_PAIRS_6 SAMPLE_PAIR_LAT(6, 7)
#define SAMPLE_PAIRS_7
#define PIXEL_GROUPS COORDINATE_GROUPS(SAMPLE_PAIRS)
#else
/* per pixel: the source offsets of two groups, then the pair */
#define PIXEL_GROUPS                                                                         \
    for (int h = 0; h < PPW; h += 2 * CW) {                                                  \
        const int ug0 = ub + h, ug1 = ug0 + CW;                                              \
        const ci u0 = ug0 + CLANES, u1 = ug1 + CLANES;                                       \
        cf bx0, by0, bx1, by1;                                                               \
        source_offset(u0, v, &bx0, &by0);                                                    \
        source_offset(u1, v, &bx1, &by1);                                                    \
        SAMPLE_PAIR(u0, ug0, bx0, by0, u1, ug1, bx1, by1)                                    \
    }
#endif
#else
#define PIXEL_GROUPS COORDINATE_GROUPS(SAMPLE_CW)
#endif

/* Undistort one image: dst (H x W x CHANNELS) from src (same size, W >= max(2, PPW)).
 * border: 0 constant (taps outside take border_value), 1 replicate. */
__kernel void KNAME(DTNAME, CHANNELS)(__global const pix_t *restrict src,
                                      __global pix_t *restrict dst,
                                      const int W, const int H,
                                      const int border, const float border_value)
{
    ROW_AND_COLUMNS;
    PIXEL_GROUPS
}

/* VW map entries from column ub */
INLINE void store_maps(__global float *restrict map_x, __global float *restrict map_y,
                       const int W, const vi u, const int v, const int ub, const vf bx, const vf by)
{
    const vf mx = TO_F(u) + bx, my = (float)v + by;
    const int first = v * W + ub;
    __global float *qx = map_x + first, *qy = map_y + first;
#if VW > 1
    if ((first & (VW - 1)) == 0) {
        *(__global vf *)qx = mx;
        *(__global vf *)qy = my;
        return;
    }
#endif
#define STORE(i) qx[i] = LANE(mx, i); qy[i] = LANE(my, i);
    FOR_LANES(STORE)
#undef STORE
}

#if CW == VW
#define STORE_CW(u, ug, bx, by) store_maps(map_x, map_y, W, u, v, ug, bx, by);
#else
#define STORE_CW(u, ug, bx, by)                                                              \
    store_maps(map_x, map_y, W, (u).lo, v, ug, (bx).lo, (by).lo);                            \
    store_maps(map_x, map_y, W, (u).hi, v, (ug) + VW, (bx).hi, (by).hi);
#endif
#define STORE_CW_LAT(g) LAT_GROUP(g, STORE_CW)

/* The source positions the undistort kernel samples, as float32 maps (W >= PPW). */
__kernel void maps(__global float *restrict map_x, __global float *restrict map_y,
                   const int W, const int H)
{
    ROW_AND_COLUMNS;
    COORDINATE_GROUPS(STORE_CW)
}

/* Which optional paths this build compiled, as a bitmask (unbend/host/source.py
 * FEATURES names the bits): tests skip, with the reason, where the path they
 * check was not compiled, and Undistorter.info() lists them. */
#if defined(SAMPLER_TAPS_C1) || defined(SAMPLER_TAPS_C3) || \
    (defined(SAMPLER_INTERIOR) && !defined(X86_INTERIOR_ROUND)) || \
    defined(SAMPLER_STORE_C3) || defined(SAMPLER_STORE_C4)
#define FEATURE_ROW_WINDOWS 1
#else
#define FEATURE_ROW_WINDOWS 0
#endif
#ifdef SAMPLER_WIDE
#define FEATURE_WIDE_SAMPLER 2
#else
#define FEATURE_WIDE_SAMPLER 0
#endif
#if CW == 16
#define FEATURE_WIDE_COORDS 4
#else
#define FEATURE_WIDE_COORDS 0
#endif
#ifdef RCP_ESTIMATE
#define FEATURE_FAST_RECIP 8
#else
#define FEATURE_FAST_RECIP 0
#endif
#ifdef LATTICE
#define FEATURE_LATTICE 16
#else
#define FEATURE_LATTICE 0
#endif
#ifdef ROW_POLY
#define FEATURE_ROW_POLY 32
#else
#define FEATURE_ROW_POLY 0
#endif
#if defined(NEWTON_WRITTEN_OUT) && REFINE > 0
#define FEATURE_NEWTON_WRITTEN_OUT 64
#else
#define FEATURE_NEWTON_WRITTEN_OUT 0
#endif
#if defined(ROW_WORDS) && ROW_WORDS
#define FEATURE_ROW_WORDS 128
#else
#define FEATURE_ROW_WORDS 0
#endif

#if defined(GAIN_BASE) && defined(LATTICE)
#define FEATURE_GAIN_LATTICE 256
#else
#define FEATURE_GAIN_LATTICE 0
#endif

#ifdef FLOOR_VF
#define FEATURE_FLOOR_PS 512
#else
#define FEATURE_FLOOR_PS 0
#endif

#ifdef X86_INTERIOR_ROUND
#define FEATURE_INTERIOR_ROUND 1024
#else
#define FEATURE_INTERIOR_ROUND 0
#endif

#if defined(LATTICE) && defined(LATTICE_FULL)
#define FEATURE_LATTICE_FULL 2048
#else
#define FEATURE_LATTICE_FULL 0
#endif
#ifdef LATTICE_2D
#define FEATURE_LATTICE_ROWS 4096
#else
#define FEATURE_LATTICE_ROWS 0
#endif
#ifdef GROUP_PAIRS
#define FEATURE_GROUP_PAIRS 16384
#else
#define FEATURE_GROUP_PAIRS 0
#endif

#if defined(LATTICE) && defined(LATTICE_FULL) && LATTICE_POINTS == 32
#define FEATURE_LATTICE_DENSE 8192
#else
#define FEATURE_LATTICE_DENSE 0
#endif

#if defined(LATTICE) && defined(LATTICE_FULL) && defined(LATTICE_QUAD)
#define FEATURE_LATTICE_QUAD 32768
#else
#define FEATURE_LATTICE_QUAD 0
#endif

/* the bilinear sampler's x86 paths that prefetch the source rows ahead (x86/rows.cl) */
#if defined(X86_PREFETCH) && INTERP == 0 && \
    (defined(SAMPLER_TAPS_C1) || defined(SAMPLER_TAPS_C3) || \
     (CHANNELS == 4 && DTYPE == 0 && defined(X86_INTERIOR_ROUND)))
#define FEATURE_PREFETCH 65536
#else
#define FEATURE_PREFETCH 0
#endif

#ifdef X86_GATHER_TAPS
#define FEATURE_GATHER 131072
#else
#define FEATURE_GATHER 0
#endif

#ifdef BLOCKS_SKIPPED
#define FEATURE_BLOCK_SKIP 262144
#else
#define FEATURE_BLOCK_SKIP 0
#endif

#ifdef X86_GATHER_FIRST
#define FEATURE_GATHER_FIRST 1048576
#else
#define FEATURE_GATHER_FIRST 0
#endif

#if defined(X86_SCALAR_TAPS) && defined(X86_GATHER_TAPS)
#define FEATURE_SCALAR_TAPS 8388608
#else
#define FEATURE_SCALAR_TAPS 0
#endif

#ifdef X86_PAIRLOAD_TAPS
#define FEATURE_PAIR_LOADS 4194304
#else
#define FEATURE_PAIR_LOADS 0
#endif

#if defined(X86_GATHER_PAIR) && defined(GROUP_PAIRS)
#define FEATURE_GATHER_PAIRS 2097152
#else
#define FEATURE_GATHER_PAIRS 0
#endif

#ifdef KINK_EXACT
#define FEATURE_KINK_EXACT 524288
#else
#define FEATURE_KINK_EXACT 0
#endif

__kernel void features(__global int *out)
{
    out[0] = FEATURE_ROW_WINDOWS | FEATURE_WIDE_SAMPLER | FEATURE_WIDE_COORDS | FEATURE_FAST_RECIP |
             FEATURE_LATTICE | FEATURE_ROW_POLY | FEATURE_NEWTON_WRITTEN_OUT | FEATURE_ROW_WORDS |
             FEATURE_GAIN_LATTICE | FEATURE_FLOOR_PS |
             FEATURE_INTERIOR_ROUND | FEATURE_LATTICE_FULL | FEATURE_LATTICE_ROWS |
             FEATURE_LATTICE_DENSE | FEATURE_GROUP_PAIRS | FEATURE_LATTICE_QUAD |
             FEATURE_PREFETCH | FEATURE_GATHER | FEATURE_BLOCK_SKIP |
             FEATURE_KINK_EXACT | FEATURE_GATHER_FIRST | FEATURE_GATHER_PAIRS |
             FEATURE_PAIR_LOADS | FEATURE_SCALAR_TAPS;
}
