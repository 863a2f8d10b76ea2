/* Pixel formats: the pixel types of DTYPE and CHANNELS and the output
 * conversion (integer outputs rounded half up and saturated).  Shared by
 * every sampler and the CPU add-ons. */
#if DTYPE == 0
#define PIXNAME uchar
#define DTNAME u8
#define MAXV 255.0f
#define TO_PIX(x) XCAT2(convert_uchar, VSUF)(x)
#elif DTYPE == 1
#define PIXNAME ushort
#define DTNAME u16
#define MAXV 65535.0f
#define TO_PIX(x) XCAT2(convert_ushort, VSUF)(x)
#elif DTYPE == 2
#define PIXNAME float
#define DTNAME f32
#else
#error "DTYPE must be 0 (uint8), 1 (uint16) or 2 (float32)"
#endif
typedef PIXNAME pix_t;
#if VW > 1
typedef XCAT2(PIXNAME, VSUF) vpix;
#else
typedef pix_t vpix;
#endif

#if CHANNELS != 1 && CHANNELS != 3 && CHANNELS != 4
#error "CHANNELS must be 1, 3 or 4"
#endif
typedef XCAT2(PIXNAME, 4) pix4;
/* the VW-pixel vector stores (CPU) are unaligned: frames start anywhere
 * 16-byte aligned (the engine works in the caller's arrays on host-memory
 * devices, see engine.USE_ZERO_COPY); on x86 an unaligned vector move costs
 * the same as an aligned one on aligned data.  Whole-pixel (pix4) accesses
 * need only the pixel's own alignment, at most 16 bytes. */
typedef struct __attribute__((packed)) { vpix v; } vpix_u;

#define CAT4(a, b, c, d) a##b##c##d
#define XCAT4(a, b, c, d) CAT4(a, b, c, d)
#define KNAME(dt, ch) XCAT4(undistort_, dt, _c, ch)

#if DTYPE == 2
#define CONVERT_OUT(val) (val)
#else
/* round half up (floor(x + 0.5) for x >= -0.5), saturate */
#define CONVERT_OUT(val) TO_PIX(SAT_ROUND(val))
INLINE float4 SAT_ROUND4(const float4 val)
{
    const float4 r = val + 0.5f;
    return r < 0.0f ? 0.0f : (r > MAXV ? MAXV : r);
}
INLINE float8 SAT_ROUND8(const float8 val)
{
    const float8 r = val + 0.5f;
    return r < 0.0f ? 0.0f : (r > MAXV ? MAXV : r);
}
INLINE vf SAT_ROUND(const vf val)
{
    const vf r = val + 0.5f;
    return r < 0.0f ? 0.0f : (r > MAXV ? MAXV : r);
}
#endif

/* PIXEL_PAIR_LERP(o, i0, i1): Eq 2-2 for lanes i0 and i1 of a uint8/uint16/float
 * RGBA lane pair at once, in pixel-vector form: the two pixels of each tap pair
 * are one float8 (RGBA RGBA), loaded by the caller's PIXPAIR(p); o (a float8,
 * declared by the caller) gets lane i0's RGBA then lane i1's.  On sample_store's
 * names src, I0, I1 (the pairs' top and bottom row indices), wx and wy.  Used by
 * the portable sampler (samplers/bilinear.cl) and the x86 add-on (x86/rows.cl). */
#define PIXEL_PAIR_LERP(o, i0, i1)                                                      \
    PIXEL_PAIR_LERP_AT(o, i0, i1, src + LANE(I0, i0), src + LANE(I0, i1),               \
                       src + LANE(I1, i0), src + LANE(I1, i1))
/* the same with the four pairs' addresses given (top row i0, i1; bottom row i0, i1) */
#define PIXEL_PAIR_LERP_AT(o, i0, i1, P0A, P0B, P1A, P1B)                               \
    {                                                                                   \
        const float8 f0a = PIXPAIR(P0A), f0b = PIXPAIR(P0B);                            \
        const float8 f1a = PIXPAIR(P1A), f1b = PIXPAIR(P1B);                            \
        const float8 a0 = (float8)(f0a.lo, f0b.lo), b0 = (float8)(f0a.hi, f0b.hi);     \
        const float8 a1 = (float8)(f1a.lo, f1b.lo), b1 = (float8)(f1a.hi, f1b.hi);     \
        const float8 wx8 = (float8)((float4)(LANE(wx, i0)), (float4)(LANE(wx, i1)));      \
        const float8 wy8 = (float8)((float4)(LANE(wy, i0)), (float4)(LANE(wy, i1)));      \
        const float8 top = a0 + wx8 * (b0 - a0), bot = a1 + wx8 * (b1 - a1);           \
        o = top + wy8 * (bot - top);                                                    \
    }

/* Shared by the samplers' sample_store (the files in samplers/), on its own names bx,
 * by (the offsets from the lanes' pixel (u, v)), u, v, W, H and interior.
 *
 * SAMPLER_CLAMP_POSITION(LO, HI): with interior 0, a non-finite position is
 * treated as (LO, LO) and the position is clamped to columns [LO, W + HI]
 * and rows [LO, H + HI], far enough out that every tap there is outside the
 * image (bilinear and nearest: -2, 1; bicubic: -3, 2).
 *
 * SAMPLER_FLOOR(fx, fy, px, py): declares the vi fx, fy = floor(px),
 * floor(py) without floor(). */
#define SAMPLER_CLAMP_POSITION(LO, HI)                                                  \
    if (!interior) {                                                                    \
        const vi fin = (bx - bx == 0.0f) & (by - by == 0.0f);    /* finite */           \
        const vf lox = TO_F(LO - u), hix = TO_F(W + HI - u);                            \
        const float loy = (float)(LO - v), hiy = (float)(H + HI - v);                   \
        bx = fin ? bx : lox;                                                            \
        by = fin ? by : (vf)(loy);                                                      \
        bx = bx < lox ? lox : (bx > hix ? hix : bx);                                    \
        by = by < loy ? (vf)(loy) : (by > hiy ? (vf)(hiy) : by);                        \
    }
#define SAMPLER_FLOOR(fx, fy, px, py)                                                   \
    vi fx = TO_I(px), fy = TO_I(py);                                                    \
    fx -= (px < TO_F(fx)) ? 1 : 0;                                                      \
    fy -= (py < TO_F(fy)) ? 1 : 0;

/* The samplers' stores, on sample_store's names q (the first output pixel),
 * first (its index in the frame) and the converted channels R, G, B, A:
 * STORE_LANE_C1/C3/C4(i) stores lane i (for FOR_LANES);
 * SAMPLER_STORE_ALIGNED_C1 stores one channel as one vector where q is
 * VW-aligned, and returns (nothing with VW 1). */
#define STORE_LANE_C1(i) q[i] = LANE(R, i);
#define STORE_LANE_C3(i) q[3 * i] = LANE(R, i); q[3 * i + 1] = LANE(G, i); q[3 * i + 2] = LANE(B, i);
#define STORE_LANE_C4(i) *(__global pix4 *)(q + 4 * i) = (pix4)(LANE(R, i), LANE(G, i), LANE(B, i), LANE(A, i));
#if VW > 1
#define SAMPLER_STORE_ALIGNED_C1                                                        \
    if ((first & (VW - 1)) == 0) {                   /* aligned: one vector store */    \
        ((__global vpix_u *)q)->v = R;                                                  \
        return;                                                                         \
    }
#else
#define SAMPLER_STORE_ALIGNED_C1
#endif

/* store_border: the VW pixels from column ub of row v all take the constant
 * border value, converted as the samplers convert a sample (rounded half up;
 * the host validates it to lie in the dtype's range).  For VW lanes whose
 * taps all lie outside the image (SAMPLER_OUTSIDE_TEST of the sampler, with
 * the constant border): the value every tap would have given, without the
 * loads and the interpolation. */
INLINE void store_border(__global pix_t *restrict dst, const int W, const int v, const int ub,
                         const float border_value)
{
#if DTYPE == 2
    const pix_t b = border_value;
#else
    const pix_t b = (pix_t)(border_value + 0.5f);
#endif
    __global pix_t *q = dst + (v * W + ub) * CHANNELS;
    for (int k = 0; k < VW * CHANNELS; ++k)
        q[k] = b;
}
