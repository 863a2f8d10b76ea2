/* The nearest-neighbour sampler (INTERP 1): VW lanes sampled and stored, in
 * portable OpenCL C.  Output pixel = the source pixel (floor(x + 0.5),
 * floor(y + 0.5)), the one whose centre is nearest (pixel centres at integer
 * coordinates), ties rounded up; its value unchanged (no arithmetic on it).
 * The float64 reference is unbend/calib/reference.py (remap_nearest); the
 * sampler interface is samplers/bilinear.cl's (README.md).  Borders as
 * remap_nearest: a chosen pixel outside the image is the border value
 * (constant; rounded as the other samplers round their results) or the
 * nearest edge pixel (replicate); a non-finite position is treated as
 * (-2, -2).
 *
 * Rounding in the offset form: x = u + b with u an integer, so
 * floor(x + 0.5) = u + floor(b + 0.5), exact in float32 except where b + 0.5
 * rounds onto an integer (within float32 rounding of a tie). */
#if INTERP == 1

/* the lanes whose pixel is inside the image (NaN: not).  The positions that
 * pick a pixel inside are [-0.5, W - 0.5); the test keeps a quarter pixel
 * in from that, so that the float32 b + 0.5 cannot round onto the far edge
 * (the lanes near the edges take the clamped path, right everywhere). */
#define SAMPLER_INTERIOR_TEST(uu, bxx, byy)                                                  \
    ((bxx >= TO_F(-(uu)) - 0.25f) & (bxx < TO_F(W - 1 - (uu)) + 0.25f) &                     \
     (byy >= (float)(-v) - 0.25f) & (byy < (float)(H - 1 - v) + 0.25f))

/* the lanes whose pixel is outside the image (NaN and infinite positions
 * included), a quarter pixel beyond the edge of [-0.5, W - 0.5) so that the
 * float32 rounding of b + 0.5 cannot pick an edge pixel: with the constant
 * border these lanes are the border value (entry.cl, store_border). */
#define SAMPLER_OUTSIDE_TEST(uu, bxx, byy)                                                   \
    (!((bxx >= TO_F(-(uu)) - 0.75f) & (bxx < TO_F(W - (uu)) - 0.25f) &                       \
       (byy >= (float)(-v) - 0.75f) & (byy < (float)(H - v) - 0.25f)))

#if DTYPE == 2
#define BORDER_PIX(bv) (bv)
#else
/* the border value (validated by the host to lie in the dtype's range),
 * rounded half up as CONVERT_OUT rounds */
#define BORDER_PIX(bv) ((pix_t)((bv) + 0.5f))
#endif

INLINE void sample_store(__global const pix_t *restrict src, __global pix_t *restrict dst,
                         const int W, const int H, const int border, const float border_value,
                         const vi u, const int v, const int ub, vf bx, vf by, const int interior)
{
    SAMPLER_CLAMP_POSITION(-2, 1)
    const vf rx = bx + 0.5f, ry = by + 0.5f;
    SAMPLER_FLOOR(fx, fy, rx, ry)
    const vi x = u + fx, y = (vi)(v) + fy;
    const vi cx = interior ? x : (x < 0 ? 0 : (x > W - 1 ? W - 1 : x));
    const vi cy = interior ? y : (y < 0 ? 0 : (y > H - 1 ? H - 1 : y));
    /* lanes that take the border value: outside, with the constant border */
    const vi out = interior ? (vi)(0) : (((x != cx) | (y != cy)) & (vi)(border == 0 ? -1 : 0));
    const vi I = (cy * W + cx) * CHANNELS;
    const pix_t bvp = BORDER_PIX(border_value);
    const int first = v * W + ub;
    __global pix_t *q = dst + first * CHANNELS;
#define OUTSIDE(i) (LANE(out, i) != 0)
#if CHANNELS == 1
    vpix R;
#define PICK(i) LANE(R, i) = OUTSIDE(i) ? bvp : src[LANE(I, i)];
    FOR_LANES(PICK)
#undef PICK
    SAMPLER_STORE_ALIGNED_C1
    FOR_LANES(STORE_LANE_C1)
#elif CHANNELS == 4
#define PICK(i) *(__global pix4 *)(q + 4 * i) = OUTSIDE(i) ? (pix4)(bvp) :              \
                                               *(__global const pix4 *)(src + LANE(I, i));
    FOR_LANES(PICK)
#undef PICK
#else
#define PICK(i) {                                                                       \
        __global const pix_t *p_ = src + LANE(I, i);                                    \
        const int o_ = OUTSIDE(i);                                                      \
        q[3 * i] = o_ ? bvp : p_[0];                                                    \
        q[3 * i + 1] = o_ ? bvp : p_[1];                                                \
        q[3 * i + 2] = o_ ? bvp : p_[2];                                                \
    }
    FOR_LANES(PICK)
#undef PICK
#endif
#undef OUTSIDE
}

#endif /* INTERP == 1 */
