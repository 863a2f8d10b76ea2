/* The bilinear sampler (INTERP 0): bilinear samples (thesis Eq 2-2) of VW
 * lanes and their store, in portable OpenCL C.  NumPy twin:
 * unbend/calib/reference.py (remap_bilinear).
 *
 * Sampler interface (README.md), for every INTERP mode's file:
 *   SAMPLER_INTERIOR_TEST(u, bx, by)   the lanes whose taps are all inside
 *                                      the image (row v, columns u, offsets bx, by)
 *   sample_store(src, dst, W, H, border, border_value, u, v, ub, bx, by, interior)
 *                                      samples and stores VW pixels; interior
 *                                      (a constant): every lane passed the test
 *
 * CPU add-ons (x86/rows.cl) take over parts of it through these hook
 * points, each tested with #ifdef and defined only for the formats an add-on
 * serves (README.md):
 *   SAMPLER_INTERIOR(src, q, W, H, interior, cx, y0, wx, wy) -> int
 *       sample and store interior lanes; 0: not done, the code below runs
 *   SAMPLER_TAPS_C1(src, W, H, interior, cx, y0, &A0, &B0, &A1, &B1) -> int
 *   SAMPLER_TAPS_C3(src, W, H, interior, cx, y0, <12 taps>) -> int
 *       the taps of interior lanes (A: left, B: right; 0: top, 1: bottom
 *       row; _c: channel); 0: not done, the per-lane loads run
 *   SAMPLER_STORE_C3(q, R, G, B), SAMPLER_STORE_C4(q, R, G, B, A)
 *       the interleaved store of the converted channels
 * The 16-lane hook (SAMPLER_WIDE) is in entry.cl. */
#if INTERP == 0

/* a lane's 2x2 neighbourhood inside the image (NaN: not) */
#define SAMPLER_INTERIOR_TEST(uu, bxx, byy)                                                  \
    ((bxx >= TO_F(-(uu))) & (bxx < TO_F(W - 1 - (uu))) &                                     \
     (byy >= (float)(-v)) & (byy < (float)(H - 1 - v)))

/* the lanes none of whose four taps is inside the image (NaN and infinite
 * positions included): the floor x0 of the column is below -1 or at least W
 * (taps x0 and x0 + 1 both outside), or the same for the row.  With the
 * constant border these lanes are the border value (entry.cl, store_border):
 * t00 + wx (t10 - t00) with four equal taps is that value exactly. */
#define SAMPLER_OUTSIDE_TEST(uu, bxx, byy)                                                   \
    (!((bxx >= TO_F(-1 - (uu))) & (bxx < TO_F(W - (uu))) &                                   \
       (byy >= (float)(-1 - v)) & (byy < (float)(H - v))))

/* One channel: select the taps from the pairs, border, Eq 2-2, convert. */
/* border mode (a kernel argument, uniform): 0 constant, 1 replicate */
#define BORDER_TAPS                                                  \
        if (border == 0) {                                           \
            t00 = m00 ? t00 : border_value;                          \
            t10 = m10 ? t10 : border_value;                          \
            t01 = m01 ? t01 : border_value;                          \
            t11 = m11 ? t11 : border_value;                          \
        }
#define CHANNEL(res, a0, b0, a1, b1)                                 \
    vpix res;                                                        \
    {                                                                \
        vf t00 = (a0), t10 = (b0), t01 = (a1), t11 = (b1);           \
        if (!interior) {                                             \
            t00 = first_is_b ? (b0) : (a0); t10 = second_is_a ? (a0) : (b0); \
            t01 = first_is_b ? (b1) : (a1); t11 = second_is_a ? (a1) : (b1); \
            BORDER_TAPS                                              \
        }                                                            \
        const vf top = t00 + wx * (t10 - t00);                       \
        const vf bot = t01 + wx * (t11 - t01);                       \
        res = CONVERT_OUT(top + wy * (bot - top));                   \
    }


/* Bilinear samples (Eq 2-2) at (u + bx, v + by), written to dst row v from
 * column ub (VW pixels), with the border semantics of
 * reference.remap_bilinear: each of the four taps outside the image is the
 * border value (constant) or the nearest edge pixel (replicate); a
 * non-finite position is treated as (-2, -2).
 *
 * The two horizontal taps are read as one pair of adjacent pixels starting
 * at column cx = x0 clamped to [0, W - 2] (W >= 2): tap x0 is the pair's
 * second pixel when x0 >= W - 1, tap x0 + 1 its first when x0 < 0, which is
 * exactly the clamp of each tap. */
INLINE void sample_store(__global const pix_t *restrict src, __global pix_t *restrict dst,
                         const int W, const int H, const int border, const float border_value,
                         const vi u, const int v, const int ub, vf bx, vf by, const int interior)
{
    /* interior (a constant at each call): every lane's 2x2 neighbourhood is
     * inside the image, so no clamping, no border and no tap selection */
    SAMPLER_CLAMP_POSITION(-2, 1)
#ifdef FLOOR_VF
    const vf flx = FLOOR_VF(bx), fly = FLOOR_VF(by);  /* an add-on's floor instruction */
    const vi fx = TO_I(flx), fy = TO_I(fly);
    const vf wx = bx - flx, wy = by - fly;
#else
    SAMPLER_FLOOR(fx, fy, bx, by)
    const vf wx = bx - TO_F(fx), wy = by - TO_F(fy);
#endif
    const vi x0 = u + fx, y0 = v + fy, y1 = y0 + 1;
    const vi cx = interior ? x0 : (x0 < 0 ? 0 : (x0 > W - 2 ? W - 2 : x0));
    const vi cy0 = interior ? y0 : (y0 < 0 ? 0 : (y0 > H - 1 ? H - 1 : y0));
    const vi cy1 = interior ? y1 : (y1 < 0 ? 0 : (y1 > H - 1 ? H - 1 : y1));
    const vi first_is_b = x0 > W - 2;                /* tap x0 is the pair's 2nd pixel */
    const vi second_is_a = x0 < 0;                   /* tap x0+1 is the pair's 1st pixel */
    const vi in_x0 = (x0 >= 0) & (x0 < W), in_x1 = (x0 >= -1) & (x0 < W - 1);
    const vi in_y0 = (y0 >= 0) & (y0 < H), in_y1 = (y0 >= -1) & (y0 < H - 1);
    const vi m00 = in_x0 & in_y0, m10 = in_x1 & in_y0, m01 = in_x0 & in_y1, m11 = in_x1 & in_y1;
    const vi I0 = (cy0 * W + cx) * CHANNELS;
    const vi I1 = interior ? I0 + W * CHANNELS : (cy1 * W + cx) * CHANNELS;
    const int first = v * W + ub;
    __global pix_t *q = dst + first * CHANNELS;

#ifdef SAMPLER_INTERIOR
    if (interior && SAMPLER_INTERIOR(src, q, W, H, interior, cx, y0, wx, wy))
        return;
#endif
#if CHANNELS == 4 && VW > 1
    if (interior) {
        /* RGBA in pixel-vector form: the two pixels of a lane pair are one
         * float8 (RGBA RGBA), so the channels need no transposing; each tap
         * is one aligned 4-element load. */
#define PIXPAIR(p) convert_float8((XCAT2(PIXNAME, 8))(*(__global const pix4 *)(p), \
                                                       *(__global const pix4 *)((p) + 4)))
#define LANE_PAIR(j, i0, i1)                                                            \
        float8 o##j;                                                                    \
        PIXEL_PAIR_LERP(o##j, i0, i1)
        LANE_PAIR(0, 0, 1)
        LANE_PAIR(1, 2, 3)
#if VW == 8
        LANE_PAIR(2, 4, 5)
        LANE_PAIR(3, 6, 7)
#endif
#if DTYPE == 2
#define OUT8(x) (x)
#elif DTYPE == 0
#define OUT8(x) convert_uchar8(SAT_ROUND8(x))
#else
#define OUT8(x) convert_ushort8(SAT_ROUND8(x))
#endif
#define PUT(j, i0, i1) { const XCAT2(PIXNAME, 8) r_ = OUT8(o##j);                        \
                         *(__global pix4 *)(q + 4 * i0) = r_.lo;                         \
                         *(__global pix4 *)(q + 4 * i1) = r_.hi; }
        PUT(0, 0, 1) PUT(1, 2, 3)
#if VW == 8
        PUT(2, 4, 5) PUT(3, 6, 7)
#endif
#undef PUT
#undef OUT8
#undef LANE_PAIR
#undef PIXPAIR
        return;
    }
#endif
#if CHANNELS == 4 && VW == 1
    /* RGBA, one pixel per work item (GPUs): each tap one aligned whole-pixel
     * vector load (uchar4 / ushort4 / float4: frames start 16-byte aligned,
     * every pixel at a multiple of its size), Eq 2-2 on the four channels at
     * once and one vector store, instead of a load per byte or channel.  The
     * same float operations per channel as CHANNEL, so the same values. */
    {
        const float4 a0 = convert_float4(*(__global const pix4 *)(src + I0));
        const float4 b0 = convert_float4(*(__global const pix4 *)(src + I0 + 4));
        const float4 a1 = convert_float4(*(__global const pix4 *)(src + I1));
        const float4 b1 = convert_float4(*(__global const pix4 *)(src + I1 + 4));
        float4 t00 = a0, t10 = b0, t01 = a1, t11 = b1;
        if (!interior) {
            t00 = first_is_b ? b0 : a0; t10 = second_is_a ? a0 : b0;
            t01 = first_is_b ? b1 : a1; t11 = second_is_a ? a1 : b1;
            if (border == 0) {
                const float4 bv = (float4)(border_value);
                t00 = m00 ? t00 : bv;
                t10 = m10 ? t10 : bv;
                t01 = m01 ? t01 : bv;
                t11 = m11 ? t11 : bv;
            }
        }
        const float4 top = t00 + wx * (t10 - t00);
        const float4 bot = t01 + wx * (t11 - t01);
#if DTYPE == 2
        *(__global pix4 *)q = top + wy * (bot - top);
#else
        *(__global pix4 *)q = XCAT2(convert_, XCAT2(PIXNAME, 4))(SAT_ROUND4(top + wy * (bot - top)));
#endif
        return;
    }
#endif

    /* one load per tap value (gathers) */
    vf A0_0, B0_0, A1_0, B1_0, A0_1, B0_1, A1_1, B1_1;
    vf A0_2, B0_2, A1_2, B1_2, A0_3, B0_3, A1_3, B1_3;
#define LOAD_CH(i, c) LANE(A0_##c, i) = (float)p0_[c]; LANE(B0_##c, i) = (float)p0_[CHANNELS + c]; \
                      LANE(A1_##c, i) = (float)p1_[c]; LANE(B1_##c, i) = (float)p1_[CHANNELS + c];
#if CHANNELS == 1
#define GATHER(i) { __global const pix_t *p0_ = src + LANE(I0, i), *p1_ = src + LANE(I1, i); \
                    LOAD_CH(i, 0) }
#elif CHANNELS == 3
#define GATHER(i) { __global const pix_t *p0_ = src + LANE(I0, i), *p1_ = src + LANE(I1, i); \
                    LOAD_CH(i, 0) LOAD_CH(i, 1) LOAD_CH(i, 2) }
#else
#define GATHER(i) { __global const pix_t *p0_ = src + LANE(I0, i), *p1_ = src + LANE(I1, i); \
                    LOAD_CH(i, 0) LOAD_CH(i, 1) LOAD_CH(i, 2) LOAD_CH(i, 3) }
#endif
#if DTYPE == 0 && defined(__ENDIAN_LITTLE__)
    /* uint8: each row's pixel pair (always inside the image: cx <= W - 2) is
     * read with one or two loads of 2 / 4 bytes instead of one per byte.
     * Unaligned loads through packed (alignment 1) structs are legal C;
     * little-endian byte order.  Measured: fewer loads and lane inserts. */
    {
        typedef struct __attribute__((packed)) { ushort v; } u16_unaligned;
        typedef struct __attribute__((packed)) { uint v; } u32_unaligned;
#define U16AT(p) ((int)((__global const u16_unaligned *)(p))->v)
#define U32AT(p) ((int)((__global const u32_unaligned *)(p))->v)
#define BYTE_F(x, k) TO_F(((x) >> (8 * (k))) & 0xFF)
#if CHANNELS == 1
        vi P0, P1;
#ifdef SAMPLER_TAPS_C1
        if (!SAMPLER_TAPS_C1(src, W, H, interior, cx, y0, &A0_0, &B0_0, &A1_0, &B1_0))
#endif
        {
#define PAIRS(i) LANE(P0, i) = U16AT(src + LANE(I0, i)); LANE(P1, i) = U16AT(src + LANE(I1, i));
        FOR_LANES(PAIRS)
        A0_0 = BYTE_F(P0, 0); B0_0 = BYTE_F(P0, 1); A1_0 = BYTE_F(P1, 0); B1_0 = BYTE_F(P1, 1);
        }
#elif CHANNELS == 3
        vi X0, Y0, X1, Y1;                           /* R0 G0 B0 R1 | G1 B1 */
#ifdef SAMPLER_TAPS_C3
        if (!SAMPLER_TAPS_C3(src, W, H, interior, cx, y0, &A0_0, &B0_0, &A1_0, &B1_0,
                             &A0_1, &B0_1, &A1_1, &B1_1, &A0_2, &B0_2, &A1_2, &B1_2))
#endif
        {
#define PAIRS(i) LANE(X0, i) = U32AT(src + LANE(I0, i)); LANE(Y0, i) = U16AT(src + LANE(I0, i) + 4); \
                 LANE(X1, i) = U32AT(src + LANE(I1, i)); LANE(Y1, i) = U16AT(src + LANE(I1, i) + 4);
        FOR_LANES(PAIRS)
        A0_0 = BYTE_F(X0, 0); A0_1 = BYTE_F(X0, 1); A0_2 = BYTE_F(X0, 2);
        B0_0 = BYTE_F(X0, 3); B0_1 = BYTE_F(Y0, 0); B0_2 = BYTE_F(Y0, 1);
        A1_0 = BYTE_F(X1, 0); A1_1 = BYTE_F(X1, 1); A1_2 = BYTE_F(X1, 2);
        B1_0 = BYTE_F(X1, 3); B1_1 = BYTE_F(Y1, 0); B1_2 = BYTE_F(Y1, 1);
        }
#else
        vi X0, Y0, X1, Y1;                           /* RGBA | RGBA */
        {
#define PAIRS(i) LANE(X0, i) = U32AT(src + LANE(I0, i)); LANE(Y0, i) = U32AT(src + LANE(I0, i) + 4); \
                 LANE(X1, i) = U32AT(src + LANE(I1, i)); LANE(Y1, i) = U32AT(src + LANE(I1, i) + 4);
        FOR_LANES(PAIRS)
        }
        A0_0 = BYTE_F(X0, 0); A0_1 = BYTE_F(X0, 1); A0_2 = BYTE_F(X0, 2); A0_3 = BYTE_F(X0, 3);
        B0_0 = BYTE_F(Y0, 0); B0_1 = BYTE_F(Y0, 1); B0_2 = BYTE_F(Y0, 2); B0_3 = BYTE_F(Y0, 3);
        A1_0 = BYTE_F(X1, 0); A1_1 = BYTE_F(X1, 1); A1_2 = BYTE_F(X1, 2); A1_3 = BYTE_F(X1, 3);
        B1_0 = BYTE_F(Y1, 0); B1_1 = BYTE_F(Y1, 1); B1_2 = BYTE_F(Y1, 2); B1_3 = BYTE_F(Y1, 3);
#endif
#undef PAIRS
#undef BYTE_F
#undef U32AT
#undef U16AT
    }
#else
#ifdef SAMPLER_TAPS_C1
    if (!SAMPLER_TAPS_C1(src, W, H, interior, cx, y0, &A0_0, &B0_0, &A1_0, &B1_0))
#endif
    {
        FOR_LANES(GATHER)
    }
#endif
#undef GATHER
    CHANNEL(R, A0_0, B0_0, A1_0, B1_0)
#if CHANNELS > 1
    CHANNEL(G, A0_1, B0_1, A1_1, B1_1)
    CHANNEL(B, A0_2, B0_2, A1_2, B1_2)
#endif
#if CHANNELS > 3
    CHANNEL(A, A0_3, B0_3, A1_3, B1_3)
#endif

    /* the stores */
#if CHANNELS == 1
    SAMPLER_STORE_ALIGNED_C1
    FOR_LANES(STORE_LANE_C1)
#elif CHANNELS == 4
#ifdef SAMPLER_STORE_C4
    SAMPLER_STORE_C4(q, R, G, B, A);
    return;
#endif
    FOR_LANES(STORE_LANE_C4)
#else
#if VW > 1
#ifdef SAMPLER_STORE_C3
    SAMPLER_STORE_C3(q, R, G, B);
    return;
#endif
    if ((first & (VW - 1)) == 0) {                   /* aligned: three interleaved vector stores */
#if VW == 4
        ((__global vpix_u *)(q))->v = (vpix)(LANE(R, 0), LANE(G, 0), LANE(B, 0), LANE(R, 1));
        ((__global vpix_u *)(q + 4))->v = (vpix)(LANE(G, 1), LANE(B, 1), LANE(R, 2), LANE(G, 2));
        ((__global vpix_u *)(q + 8))->v = (vpix)(LANE(B, 2), LANE(R, 3), LANE(G, 3), LANE(B, 3));
#else
        ((__global vpix_u *)(q))->v = (vpix)(LANE(R, 0), LANE(G, 0), LANE(B, 0), LANE(R, 1),
                                       LANE(G, 1), LANE(B, 1), LANE(R, 2), LANE(G, 2));
        ((__global vpix_u *)(q + 8))->v = (vpix)(LANE(B, 2), LANE(R, 3), LANE(G, 3), LANE(B, 3),
                                           LANE(R, 4), LANE(G, 4), LANE(B, 4), LANE(R, 5));
        ((__global vpix_u *)(q + 16))->v = (vpix)(LANE(G, 5), LANE(B, 5), LANE(R, 6), LANE(G, 6),
                                            LANE(B, 6), LANE(R, 7), LANE(G, 7), LANE(B, 7));
#endif
        return;
    }
#endif
    FOR_LANES(STORE_LANE_C3)
#endif
}

#endif /* INTERP == 0 */
