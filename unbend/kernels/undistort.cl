/* unbend: per-pixel undistortion with the closed-form inverse (thesis ch. 5),
 * optional Newton refinement on the forward model, and bilinear sampling
 * (thesis Eq 2-2).
 *
 * Pixel convention: pixel centres at integer coordinates, (0, 0) is the
 * centre of the top-left pixel (as OpenCV).  Images are HxWxC interleaved,
 * row-major, tightly packed.
 *
 * Geometry, for output pixel q = (u, v):
 *   a   = q - c                         (c: forward / framing centre, split
 *                                         into an integer CXI and fraction CXF)
 *   p   = c + a / s                     (undistorted position, framing scale s)
 *   t   = a / (s L)                     (normalised, relative to c)
 *   xi  = t + (c - c_inv) / L           (normalised, relative to the inverse's centre)
 *   d   = D_inv(xi)                     (inverse model's normalised displacement, Eq 6-1)
 *   REFINE times:  e = d + D_fwd(t + d);  d -= J_fwd(t + d)^-1 e   (Newton)
 *   source position x_d = p + L d = q + b,  b = a (1/s - 1) + L d
 * Working with the offset b keeps float32 well conditioned on big frames.
 *
 * With INVERSE_KIND 1 (an OpenCV calibration) the source position is instead
 * OpenCV's own closed form (initUndistortRectifyMap), evaluated exactly (no
 * fitted inverse, no Newton steps, no framing scale: new_K frames the output).
 *
 * Each work item computes PPW consecutive output pixels of one row, VW at a
 * time as one OpenCL vector (PPW = VW = 1 on GPUs; on CPUs VW = 8, PPW = 16,
 * and on AVX-512 the coordinate function on all 16 at once, see CW).
 * Explicit vectors because PoCL's work-group vectoriser gives up on this
 * kernel (LLVM's SLP pass
 * pairs the x and y arithmetic into 2-wide vectors first, and the loop
 * vectoriser then refuses the work-item loop).  The per-row terms (y) are
 * scalars.  The coordinate function (source_offset) is the same for both
 * kernels.  Other PoCL facts this code follows (measured, PoCL 3.0):
 * private arrays live in per-work-item memory and vloadn/vstoren are
 * out-of-line calls, so lanes are moved with .sN components; helpers must
 * be always_inline; work items past the edge clamp instead of branching.
 * When all VW pixels' 2x2 neighbourhoods are inside the image (the common
 * case) a specialised copy of the sampler skips clamps and borders; RGBA
 * then works on whole pixels (float8 = two RGBA pixels).
 *
 * Every macro has a default here, so the file compiles on its own; the host
 * (unbend/host/codegen.py) sets them with -D options.  Hot code avoids the
 * floor/clamp/fmin/fmax built-ins (slow scalar calls on PoCL): casts,
 * comparisons and ?: instead.
 */

/* ---------------------------------------------------------------- options */
#ifndef DTYPE
#define DTYPE 0              /* 0: uint8, 1: uint16, 2: float32 */
#endif
#ifndef CHANNELS
#define CHANNELS 1           /* 1, 3 or 4, interleaved */
#endif
#ifndef REFINE
#define REFINE 0             /* Newton steps on the forward model: 0, 1, 2 */
#endif
#ifndef VW
#define VW 1                 /* output pixels per sampler call (one vector), along x: 1, 4 or 8
                                (16 crashes PoCL on AVX2: the 512-bit vector ABI);
                                the image width must be at least VW */
#endif

#ifndef INVERSE_KIND
#define INVERSE_KIND 0       /* how output pixels map to source positions:
                                0: Brown closed-form inverse + REFINE Newton steps (below);
                                1: OpenCV's own closed form (initUndistortRectifyMap), exact */
#endif

/* OpenCV model (INVERSE_KIND 1): host-computed float64 constants, rounded to float32.
 * x = u IFX + OX, y = v IFY + OY (normalised, from inv(new_K)); K1..K6, P1, P2, S1..S4
 * in OpenCV's meaning; T0..T8 the tilt matrix (row-major); FX, FY, CX, CY of K.
 * RATIONAL / PRISM / TILT switch the optional steps on. */
#ifndef RATIONAL
#define RATIONAL 0
#endif
#ifndef PRISM
#define PRISM 0
#endif
#ifndef TILT
#define TILT 0
#endif
#ifndef OCV_IFX
#define OCV_IFX 1.0f
#endif
#ifndef OCV_IFY
#define OCV_IFY 1.0f
#endif
#ifndef OCV_OX
#define OCV_OX 0.0f
#endif
#ifndef OCV_OY
#define OCV_OY 0.0f
#endif
#ifndef OCV_K1
#define OCV_K1 0.0f
#endif
#ifndef OCV_K2
#define OCV_K2 0.0f
#endif
#ifndef OCV_K3
#define OCV_K3 0.0f
#endif
#ifndef OCV_K4
#define OCV_K4 0.0f
#endif
#ifndef OCV_K5
#define OCV_K5 0.0f
#endif
#ifndef OCV_K6
#define OCV_K6 0.0f
#endif
#ifndef OCV_P1
#define OCV_P1 0.0f
#endif
#ifndef OCV_P2
#define OCV_P2 0.0f
#endif
#ifndef OCV_S1
#define OCV_S1 0.0f
#endif
#ifndef OCV_S2
#define OCV_S2 0.0f
#endif
#ifndef OCV_S3
#define OCV_S3 0.0f
#endif
#ifndef OCV_S4
#define OCV_S4 0.0f
#endif
#ifndef OCV_T0
#define OCV_T0 1.0f
#endif
#ifndef OCV_T1
#define OCV_T1 0.0f
#endif
#ifndef OCV_T2
#define OCV_T2 0.0f
#endif
#ifndef OCV_T3
#define OCV_T3 0.0f
#endif
#ifndef OCV_T4
#define OCV_T4 1.0f
#endif
#ifndef OCV_T5
#define OCV_T5 0.0f
#endif
#ifndef OCV_T6
#define OCV_T6 0.0f
#endif
#ifndef OCV_T7
#define OCV_T7 0.0f
#endif
#ifndef OCV_T8
#define OCV_T8 1.0f
#endif
#ifndef OCV_FX
#define OCV_FX 1.0f
#endif
#ifndef OCV_FY
#define OCV_FY 1.0f
#endif
#ifndef OCV_CX
#define OCV_CX 0.0f
#endif
#ifndef OCV_CY
#define OCV_CY 0.0f
#endif

/* framing: centre c = (CXI + CXF, CYI + CYF), L = LEN, INV_SL = 1/(s L), SM1 = 1/s - 1 */
#ifndef CXI
#define CXI 0
#endif
#ifndef CYI
#define CYI 0
#endif
#ifndef CXF
#define CXF 0.0f
#endif
#ifndef CYF
#define CYF 0.0f
#endif
#ifndef LEN
#define LEN 1.0f
#endif
#ifndef INV_SL
#define INV_SL 1.0f
#endif
#ifndef HAS_SCALE
#define HAS_SCALE 0
#endif
#ifndef SM1
#define SM1 0.0f
#endif
#ifndef DCX
#define DCX 0.0f             /* (c - c_inv) / L */
#endif
#ifndef DCY
#define DCY 0.0f
#endif

/* models, normalised (centre 0): NR radial K1.., NT tangential P1.., gain */
#ifndef INV_NR
#define INV_NR 0
#endif
#ifndef INV_NT
#define INV_NT 0
#endif
#ifndef INV_GAIN
#define INV_GAIN 0           /* 0 none, 1 conic, 2 zero-order, 3 first-order, 4 sine */
#endif
#ifndef FWD_NR
#define FWD_NR 0
#endif
#ifndef FWD_NT
#define FWD_NT 0
#endif
#ifndef FWD_GAIN
#define FWD_GAIN 0
#endif
#ifndef INV_K1
#define INV_K1 0.0f
#endif
#ifndef INV_K2
#define INV_K2 0.0f
#endif
#ifndef INV_K3
#define INV_K3 0.0f
#endif
#ifndef INV_K4
#define INV_K4 0.0f
#endif
#ifndef INV_K5
#define INV_K5 0.0f
#endif
#ifndef INV_K6
#define INV_K6 0.0f
#endif
#ifndef INV_K7
#define INV_K7 0.0f
#endif
#ifndef INV_K8
#define INV_K8 0.0f
#endif
#ifndef INV_K9
#define INV_K9 0.0f
#endif
#ifndef INV_P1
#define INV_P1 0.0f
#endif
#ifndef INV_P2
#define INV_P2 0.0f
#endif
#ifndef INV_P3
#define INV_P3 0.0f
#endif
#ifndef INV_P4
#define INV_P4 0.0f
#endif
#ifndef INV_P5
#define INV_P5 0.0f
#endif
#ifndef INV_P6
#define INV_P6 0.0f
#endif
#ifndef INV_P7
#define INV_P7 0.0f
#endif
#ifndef INV_P8
#define INV_P8 0.0f
#endif
#ifndef INV_P9
#define INV_P9 0.0f
#endif
#ifndef INV_GA
#define INV_GA 0.0f
#endif
#ifndef INV_GB
#define INV_GB 1.0f
#endif
#ifndef INV_GC
#define INV_GC 1.0f
#endif
#ifndef INV_GALPHA
#define INV_GALPHA 0.0f
#endif
#ifndef INV_GCA
#define INV_GCA 1.0f
#endif
#ifndef INV_GSA
#define INV_GSA 0.0f
#endif
#ifndef FWD_K1
#define FWD_K1 0.0f
#endif
#ifndef FWD_K2
#define FWD_K2 0.0f
#endif
#ifndef FWD_K3
#define FWD_K3 0.0f
#endif
#ifndef FWD_K4
#define FWD_K4 0.0f
#endif
#ifndef FWD_K5
#define FWD_K5 0.0f
#endif
#ifndef FWD_K6
#define FWD_K6 0.0f
#endif
#ifndef FWD_K7
#define FWD_K7 0.0f
#endif
#ifndef FWD_K8
#define FWD_K8 0.0f
#endif
#ifndef FWD_K9
#define FWD_K9 0.0f
#endif
#ifndef FWD_P1
#define FWD_P1 0.0f
#endif
#ifndef FWD_P2
#define FWD_P2 0.0f
#endif
#ifndef FWD_P3
#define FWD_P3 0.0f
#endif
#ifndef FWD_P4
#define FWD_P4 0.0f
#endif
#ifndef FWD_P5
#define FWD_P5 0.0f
#endif
#ifndef FWD_P6
#define FWD_P6 0.0f
#endif
#ifndef FWD_P7
#define FWD_P7 0.0f
#endif
#ifndef FWD_P8
#define FWD_P8 0.0f
#endif
#ifndef FWD_P9
#define FWD_P9 0.0f
#endif
#ifndef FWD_GA
#define FWD_GA 0.0f
#endif
#ifndef FWD_GB
#define FWD_GB 1.0f
#endif
#ifndef FWD_GC
#define FWD_GC 1.0f
#endif
#ifndef FWD_GALPHA
#define FWD_GALPHA 0.0f
#endif
#ifndef FWD_GCA
#define FWD_GCA 1.0f
#endif
#ifndef FWD_GSA
#define FWD_GSA 0.0f
#endif

#define TWO_PI_F 6.28318530717958647692f
/* helpers must be inlined: a call inside the work-item loop stops PoCL's vectoriser */
#define INLINE static inline __attribute__((always_inline))

#define CAT2(a, b) a##b
#define XCAT2(a, b) CAT2(a, b)

/* --------------------------------------------------------- vector lanes */
/* LANE(v, i) is lane i of a vector; FOR_LANES(M) expands M(0) ... M(VW-1).
 * No private arrays and no vloadn / vstoren: PoCL keeps private arrays in
 * per-work-item memory and compiles vloadn / vstoren to calls. */
#if VW == 1
typedef float vf;
typedef int vi;
#define VSUF
#define LANES 0
#define LANE(v, i) (v)
#define FOR_LANES(M) M(0)
#define ALL_LANES(m) (m)
#elif VW == 4
#define VSUF 4
#define LANES ((int4)(0, 1, 2, 3))
#define LANE(v, i) ((v).s##i)
#define FOR_LANES(M) M(0) M(1) M(2) M(3)
#define ALL_LANES(m) ((m).s0 & (m).s1 & (m).s2 & (m).s3)
#elif VW == 8
#define VSUF 8
#define LANES ((int8)(0, 1, 2, 3, 4, 5, 6, 7))
#define LANE(v, i) ((v).s##i)
#define FOR_LANES(M) M(0) M(1) M(2) M(3) M(4) M(5) M(6) M(7)
/* lanes are 0 or -1: all set iff the 8 bytes of their narrowing are; one
 * test instead of seven ANDs of extracted lanes (measured 4-6 % of the kernel) */
#define ALL_LANES(m) (as_ulong(convert_char8(m)) == 0xFFFFFFFFFFFFFFFFUL)
#else
#error "VW must be 1, 4 or 8"
#endif
#if VW > 1
typedef XCAT2(float, VSUF) vf;
typedef XCAT2(int, VSUF) vi;
#endif
#define TO_F(x) XCAT2(convert_float, VSUF)(x)
#define TO_I(x) XCAT2(convert_int, VSUF)(x)     /* rounds towards zero */

/* A work item does PPW pixels: VW, or 16 or 64 on CPUs with VW 8 (64: the
 * Newton lattice below).  The coordinate function works on CW lanes: on
 * AVX-512 CPUs 16 source positions as one float16 (one zmm instruction
 * where float8 is one ymm: the coordinate function is arithmetic bound,
 * measured 20 % of the gray8 kernel), sampled in one pass (sample16) or as
 * two halves of 8; elsewhere CW = VW. */
#ifndef PPW
#define PPW VW               /* output pixels per work item along x */
#endif
#if PPW != VW && !(VW == 8 && (PPW == 16 || PPW == 64))
#error "PPW must be VW, or 16 or 64 with VW 8"
#endif
#ifndef CW
#if PPW >= 16 && VW == 8 && defined(__AVX512F__) && !defined(NO_WIDE_COORDS)
#define CW 16                /* float16 is one zmm register */
#else
#define CW VW                /* elsewhere VW lanes at a time (float16 built-ins are calls
                                with 512-bit vector arguments, which crash PoCL on AVX2) */
#endif
#endif
#if CW == VW
typedef vf cf;
typedef vi ci;
#define CSUF VSUF
#define CLANES LANES
#elif CW == 16 && VW == 8 && PPW >= 16
typedef float16 cf;
typedef int16 ci;
#define CSUF 16
#define CLANES ((int16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#else
#error "CW must be VW, or 16 with VW 8 and PPW 16 or 64"
#endif
#define CTO_F(x) XCAT2(convert_float, CSUF)(x)

/* RECIP(x): 1 / x to within about 1 ulp for the Newton step's 1 / det, where
 * a correctly rounded division is not needed (det is near 1 and scales a
 * correction of at most a few pixels).  x86: the hardware estimate
 * (rcp14ps on AVX-512, 2^-14; rcpps, 2^-12) and one Newton-Raphson step
 * r (2 - x r), about 6x cheaper than vdivps zmm; elsewhere 1.0f / x. */
#if defined(__has_builtin) && !defined(NO_FAST_RECIP)
#if CW == 16 && defined(__AVX512F__)
#if __has_builtin(__builtin_ia32_rcp14ps512_mask)
#define RCP_ESTIMATE(x) __builtin_ia32_rcp14ps512_mask((x), (cf)(0.0f), (ushort)0xffff)
#endif
#elif CW == 8 && defined(__AVX512VL__)
#if __has_builtin(__builtin_ia32_rcp14ps256_mask)
#define RCP_ESTIMATE(x) __builtin_ia32_rcp14ps256_mask((x), (cf)(0.0f), (uchar)0xff)
#endif
#elif CW == 8 && defined(__AVX__)
#if __has_builtin(__builtin_ia32_rcpps256)
#define RCP_ESTIMATE(x) __builtin_ia32_rcpps256(x)
#endif
#elif CW == 4 && defined(__SSE__)
#if __has_builtin(__builtin_ia32_rcpps)
#define RCP_ESTIMATE(x) __builtin_ia32_rcpps(x)
#endif
#endif
#endif
#ifdef RCP_ESTIMATE
INLINE cf RECIP(const cf x)
{
    const cf r = RCP_ESTIMATE(x);
    return r + r * (1.0f - x * r);
}
#else
#define RECIP(x) (1.0f / (x))
#endif

/* ------------------------------------------------------------- the model */

/* Angular gain f(theta) of Gain.evaluate at normalised (x, y), r2 = x^2 + y^2.
 * Returns f; with jac, also (df/dx, df/dy) = df/dtheta * (-y, x) / r2 (0 at r = 0).
 * conic and sine use cos t, sin t from the direction (no atan2); zero- and
 * first-order need t itself: t = atan2(y, x) - alpha wrapped to [0, 2 pi). */
INLINE cf gain_eval(const int kind, const float ga, const float gb, const float gc,
                    const float galpha, const float gca, const float gsa,
                    const cf x, const cf y, const cf r2, const int jac, cf *dfx, cf *dfy)
{
    cf f = 1.0f, df = 0.0f;
    if (kind == 1 || kind == 4) {
        const ci nz = r2 > 0.0f;
        const cf ir = 1.0f / sqrt(nz ? r2 : 1.0f);
        const cf cx = nz ? x * ir : 1.0f, sy = nz ? y * ir : 0.0f;     /* cos, sin theta */
        const cf ct = cx * gca + sy * gsa;                             /* cos t */
        const cf st = sy * gca - cx * gsa;                             /* sin t */
        if (kind == 1) {
            f = sqrt(ct * ct + (gb * gb) * st * st);
            if (jac) df = f > 0.0f ? (gb * gb - 1.0f) * st * ct / f : 0.0f;
        } else {
            f = ga * st + gb;
            if (jac) df = ga * ct;
        }
    } else if (kind == 2 || kind == 3) {
        cf t = atan2(y, x) - galpha;
        t = t < 0.0f ? t + TWO_PI_F : t;
        t = t < 0.0f ? t + TWO_PI_F : t;
        if (kind == 2) {
            f = ga * (t * t - TWO_PI_F * t) + gb;
            if (jac) df = ga * (2.0f * t - TWO_PI_F);
        } else {
            const cf tb = t - gb, tp = t - TWO_PI_F;
            f = ga * t * tb * tp + gc;
            if (jac) df = ga * (tb * tp + t * tp + t * tb);
        }
    }
    if (jac) {
        const cf inv = r2 > 0.0f ? 1.0f / r2 : 0.0f;
        *dfx = -df * y * inv;
        *dfy = df * x * inv;
    }
    return f;
}

/* Displacement (ox, oy) of a normalised Brown model with gain (Eq 6-1) at
 * (x, y); with jac also the Jacobian of (x, y) -> (x + ox, y + oy), exactly as
 * BrownModel.apply_with_jacobian.  nr, nt, k, p and the gain are
 * compile-time constants at every call, so the loops unroll and fold.  Terms
 * of absent parts (no gain, no P3...) are left out rather than multiplied by
 * a constant 0, which the compiler may not fold (x * 0 is not 0 for inf or
 * NaN): the no-gain, P1 P2 case is the hot one and costs about half. */
INLINE void brown_eval(const cf x, const cf y,
                       const int nr, const float *k, const int nt, const float *p,
                       const int gk, const float ga, const float gb, const float gc,
                       const float galpha, const float gca, const float gsa,
                       const int jac, cf *ox, cf *oy, cf *jxx, cf *jxy, cf *jyx, cf *jyy)
{
    const cf r2 = x * x + y * y;
    cf dx = 0.0f, dy = 0.0f;
    cf axx = 1.0f, axy = 0.0f, ayx = 0.0f, ayy = 1.0f;
    if (nr > 0) {
        const int top = nr > 0 ? nr - 1 : 0;
        cf R = k[top], dR = (float)nr * k[top];
        for (int i = nr - 2; i >= 0; --i)
            R = R * r2 + k[i];
        R = R * r2;                                        /* sum K_i r^2i */
        if (jac) {
            for (int i = nr - 2; i >= 0; --i)
                dR = dR * r2 + (float)(i + 1) * k[i];      /* dR / d(r^2) */
        }
        if (gk) {
            cf dgx = 0.0f, dgy = 0.0f;
            const cf g = gain_eval(gk, ga, gb, gc, galpha, gca, gsa, x, y, r2, jac, &dgx, &dgy);
            const cf gR = g * R;
            dx = x * gR;
            dy = y * gR;
            if (jac) {
                const cf g2dR = 2.0f * g * dR;
                axx += gR + x * (R * dgx + g2dR * x);
                axy += x * (R * dgy + g2dR * y);
                ayx += y * (R * dgx + g2dR * x);
                ayy += gR + y * (R * dgy + g2dR * y);
            }
        } else {
            dx = x * R;
            dy = y * R;
            if (jac) {                                     /* symmetric: axy = ayx */
                const cf hx = 2.0f * dR * x, hy = 2.0f * dR * y;
                axx += R + hx * x;
                axy = hx * y;
                ayx = axy;
                ayy += R + hy * y;
            }
        }
    }
    if (nt >= 2) {
        const float p1 = p[0], p2 = p[1];
        const cf xy = x * y;
        const cf tx = p1 * (r2 + 2.0f * x * x) + (2.0f * p2) * xy;
        const cf ty = (2.0f * p1) * xy + p2 * (r2 + 2.0f * y * y);
        if (nt > 2) {
            const int top = nt > 2 ? nt - 1 : 2;
            cf acc = p[top], dS = (float)(nt - 2) * p[top];
            for (int j = nt - 2; j >= 2; --j)
                acc = acc * r2 + p[j];
            const cf S = 1.0f + acc * r2;
            dx += tx * S;
            dy += ty * S;
            if (jac) {
                for (int j = nt - 2; j >= 2; --j)
                    dS = dS * r2 + (float)(j - 1) * p[j];
                const cf cross = ((2.0f * p1) * y + (2.0f * p2) * x) * S;
                axx += ((6.0f * p1) * x + (2.0f * p2) * y) * S + 2.0f * tx * dS * x;
                axy += cross + 2.0f * tx * dS * y;
                ayx += cross + 2.0f * ty * dS * x;
                ayy += ((2.0f * p1) * x + (6.0f * p2) * y) * S + 2.0f * ty * dS * y;
            }
        } else {
            dx += tx;
            dy += ty;
            if (jac) {
                const cf cross = (2.0f * p1) * y + (2.0f * p2) * x;
                axx += (6.0f * p1) * x + (2.0f * p2) * y;
                axy += cross;
                ayx += cross;
                ayy += (2.0f * p1) * x + (6.0f * p2) * y;
            }
        }
    }
    *ox = dx;
    *oy = dy;
    if (jac) {
        *jxx = axx; *jxy = axy; *jyx = ayx; *jyy = ayy;
    }
}

#define INV_ARGS INV_NR, ki, INV_NT, pi_, INV_GAIN, INV_GA, INV_GB, INV_GC, INV_GALPHA, INV_GCA, INV_GSA
#define FWD_ARGS FWD_NR, kf, FWD_NT, pf, FWD_GAIN, FWD_GA, FWD_GB, FWD_GC, FWD_GALPHA, FWD_GCA, FWD_GSA

/* The one coordinate function of both kernels: the source offsets (bx, by)
 * of the output pixels (u, v) (u: VW columns, v: one row); the source
 * positions are (u + bx, v + by). */
#if INVERSE_KIND == 1
/* OpenCV's closed form, in the order of initUndistortRectifyMap (R = I):
 *   x = u IFX + OX, y = v IFY + OY, r2 = x^2 + y^2
 *   kr = (1 + r2 (k1 + r2 (k2 + r2 k3))) [/ (1 + r2 (k4 + r2 (k5 + r2 k6)))]   (RATIONAL)
 *   xd = x kr + p1 2xy + p2 (r2 + 2x^2),  yd = y kr + p1 (r2 + 2y^2) + p2 2xy
 *   [xd += r2 (s1 + s2 r2), yd += r2 (s3 + s4 r2)]                              (PRISM)
 *   [(X, Y, W) = T (xd, yd, 1), xd = X / W, yd = Y / W  (W == 0: no division)]  (TILT)
 *   source = (fx xd + cx, fy yd + cy)
 * The y terms are per row (scalars). */
INLINE void source_offset(const ci u, const int v, cf *bx, cf *by)
{
    const cf fu = CTO_F(u);
    const cf x = fu * OCV_IFX + OCV_OX;
    const float y = (float)v * OCV_IFY + OCV_OY;          /* per row */
    const float y2 = y * y;
    const cf x2 = x * x;
    const cf r2 = x2 + y2;
    cf kr = 1.0f + r2 * (OCV_K1 + r2 * (OCV_K2 + r2 * OCV_K3));
#if RATIONAL
    kr = kr / (1.0f + r2 * (OCV_K4 + r2 * (OCV_K5 + r2 * OCV_K6)));
#endif
    const cf xy2 = 2.0f * x * y;
    cf xd = x * kr + OCV_P1 * xy2 + OCV_P2 * (r2 + 2.0f * x2);
    cf yd = y * kr + OCV_P1 * (r2 + 2.0f * y2) + OCV_P2 * xy2;
#if PRISM
    xd += r2 * (OCV_S1 + OCV_S2 * r2);
    yd += r2 * (OCV_S3 + OCV_S4 * r2);
#endif
#if TILT
    const cf X = OCV_T0 * xd + OCV_T1 * yd + OCV_T2;
    const cf Y = OCV_T3 * xd + OCV_T4 * yd + OCV_T5;
    const cf Wt = OCV_T6 * xd + OCV_T7 * yd + OCV_T8;
    const cf iw = Wt != 0.0f ? 1.0f / Wt : 1.0f;
    xd = X * iw;
    yd = Y * iw;
#endif
    *bx = (OCV_FX * xd + OCV_CX) - fu;
    *by = (OCV_FY * yd + OCV_CY) - (float)v;
}
#else
/* The closed-form inverse (Eq 2-1 form, thesis ch. 5) at output pixel
 * offsets (ax, ay) from the centre: t = a / L (normalised) and the
 * normalised displacement d, so the source is c + L (t + d) (+ scale). */
/* ROW_POLY: for the common inverse (radial terms, P1 P2 or none, no gain)
 * the row's y is a constant, so with X = x^2 and c = y^2 each displacement
 * is a polynomial in X whose coefficients are per-row scalars:
 *   R(X) = sum_i k_i (X + c)^i = sum_j a_j X^j,  a_j = sum_i k_i C(i, j) c^(i - j)
 *   dx = x (R(X) + 2 p2 y) + 3 p1 X + p1 c
 *   dy = y R(X) + p2 X + 3 p2 c + (2 p1 y) x
 * (Eq 2-1 with r^2 = X + c, rearranged): about 12 vector operations for
 * R3P2 instead of about 22 (the scalar coefficients cost some 20 scalar
 * operations per call, shared by all CW lanes); measured 2-5 % off the 1080p
 * kernels, within one float32 ulp of brown_eval.  -DNO_ROW_POLY: brown_eval. */
#if INV_GAIN == 0 && INV_NR >= 1 && (INV_NT == 0 || INV_NT == 2) && !defined(NO_ROW_POLY)
#define ROW_POLY 1
/* binomial coefficients C(n, k) for n, k <= 9 (exact in float) */
__constant float BINOM[10][10] = {
    {1}, {1, 1}, {1, 2, 1}, {1, 3, 3, 1}, {1, 4, 6, 4, 1}, {1, 5, 10, 10, 5, 1},
    {1, 6, 15, 20, 15, 6, 1}, {1, 7, 21, 35, 35, 21, 7, 1}, {1, 8, 28, 56, 70, 56, 28, 8, 1},
    {1, 9, 36, 84, 126, 126, 84, 36, 9, 1}};
#endif

INLINE void closed_form(const cf ax, const float ay, cf *tx, cf *ty, cf *dx, cf *dy)
{
    const float ki[9] = {INV_K1, INV_K2, INV_K3, INV_K4, INV_K5, INV_K6, INV_K7, INV_K8, INV_K9};
    *tx = ax * INV_SL;
    const float tys = ay * INV_SL;
    *ty = (cf)(tys);
#ifdef ROW_POLY
    const float y = tys + DCY, c = y * y;
    float A[INV_NR + 1], B[INV_NR + 1];
#pragma unroll
    for (int j = 0; j <= INV_NR; ++j) {
        float a = 0.0f;
#pragma unroll
        for (int i = INV_NR; i >= (j > 0 ? j : 1); --i)
            a = a * c + ki[i - 1] * BINOM[i][j];
        if (j == 0)
            a *= c;                                      /* c^(i - j) from i = 1 */
        A[j] = a;
        B[j] = y * a;
    }
#if INV_NT == 2
    A[0] += (2.0f * INV_P2) * y;
    B[0] += (3.0f * INV_P2) * c;
    B[1] += INV_P2;
#endif
    const cf x = *tx + DCX, X = x * x;
    cf PA = A[INV_NR], PB = B[INV_NR];
#pragma unroll
    for (int j = INV_NR - 1; j >= 0; --j) {
        PA = PA * X + A[j];
        PB = PB * X + B[j];
    }
#if INV_NT == 2
    *dx = x * PA + ((3.0f * INV_P1) * X + INV_P1 * c);
    *dy = PB + ((2.0f * INV_P1) * y) * x;
#else
    *dx = x * PA;
    *dy = PB;
#endif
#else
    const float pi_[9] = {INV_P1, INV_P2, INV_P3, INV_P4, INV_P5, INV_P6, INV_P7, INV_P8, INV_P9};
    cf j0, j1, j2, j3;
    brown_eval(*tx + DCX, *ty + DCY, INV_ARGS, 0, dx, dy, &j0, &j1, &j2, &j3);
#endif
}

/* REFINE Newton steps on the forward model: d such that forward(t + d) = t */
INLINE void newton_steps(const cf tx, const cf ty, cf *dxp, cf *dyp)
{
    cf dx = *dxp, dy = *dyp;
#if REFINE > 0
    const float kf[9] = {FWD_K1, FWD_K2, FWD_K3, FWD_K4, FWD_K5, FWD_K6, FWD_K7, FWD_K8, FWD_K9};
    const float pf[9] = {FWD_P1, FWD_P2, FWD_P3, FWD_P4, FWD_P5, FWD_P6, FWD_P7, FWD_P8, FWD_P9};
    for (int s = 0; s < REFINE; ++s) {
        cf ex = dx, ey = dy, a = 1.0f, b = 0.0f, c, d = 1.0f;   /* forward(t + d) - t; Jacobian */
#if FWD_GAIN == 0 && FWD_NT <= 2 && !defined(GENERIC_NEWTON)
        /* The common forward model (radial terms, P1 P2, no gain) written
         * out: its Jacobian is symmetric (c = b), 2 dR/d(r^2) is evaluated
         * directly and 1 + R is shared; about 45 vector operations a step. */
        const cf X = tx + dx, Y = ty + dy;
        const cf r2 = X * X + Y * Y;
#if FWD_NR > 0
        cf R = kf[FWD_NR - 1], h = (2.0f * FWD_NR) * kf[FWD_NR - 1];   /* h = 2 dR / d(r^2) */
        for (int i = FWD_NR - 2; i >= 0; --i) {
            R = R * r2 + kf[i];
            h = h * r2 + (2.0f * (i + 1)) * kf[i];
        }
        R = R * r2;
        ex += X * R;
        ey += Y * R;
        const cf hX = h * X;
        a = 1.0f + R;
        d = a + (h * Y) * Y;
        a = a + hX * X;
        b = hX * Y;
#endif
#if FWD_NT == 2
        const float p1 = FWD_P1, p2 = FWD_P2;
        const cf XY = X * Y;
        ex += p1 * (r2 + 2.0f * X * X) + (2.0f * p2) * XY;
        ey += (2.0f * p1) * XY + p2 * (r2 + 2.0f * Y * Y);
        a += (6.0f * p1) * X + (2.0f * p2) * Y;
        b += (2.0f * p1) * Y + (2.0f * p2) * X;
        d += (2.0f * p1) * X + (6.0f * p2) * Y;
#endif
        c = b;
#else
        cf ox, oy;
        brown_eval(tx + dx, ty + dy, FWD_ARGS, 1, &ox, &oy, &a, &b, &c, &d);
        ex += ox;
        ey += oy;
#endif
        const cf idet = RECIP(a * d - b * c);
        dx -= (d * ex - b * ey) * idet;
        dy -= (a * ey - c * ex) * idet;
    }
#endif
    *dxp = dx;
    *dyp = dy;
}

/* pixel offsets (bx, by) from the normalised displacement */
INLINE void offsets(const cf ax, const float ay, const cf dx, const cf dy, cf *bx, cf *by)
{
#if HAS_SCALE
    *bx = ax * SM1 + LEN * dx;
    *by = ay * SM1 + LEN * dy;
#else
    *bx = LEN * dx;
    *by = LEN * dy;
#endif
}

INLINE void source_offset(const ci u, const int v, cf *bx, cf *by)
{
    const cf ax = CTO_F(u - CXI) - CXF;
    const float ay = (float)(v - CYI) - CYF;                      /* per row */
    cf tx, ty, dx, dy;
    closed_form(ax, ay, &tx, &ty, &dx, &dy);
    newton_steps(tx, ty, &dx, &dy);
    offsets(ax, ay, dx, dy, bx, by);
}

/* ----------------------------------------------- the Newton lattice (CPU) */
/* With 64 pixels per work item (CPU, VW 8), the Newton steps run at 16
 * points of the item's row segment, at columns ub + 4.2 k (k = 0..15,
 * 0 and 63 included), and the correction they make to the closed form is
 * interpolated linearly to the 64 pixels; the closed form itself is still
 * evaluated at every pixel.  The correction is small (under 0.6 px at the
 * corners of the bench's strong lens) and smooth, so the interpolation
 * adds little: measured on that lens, 4.7e-5 px max over every pixel of
 * the 1080p frame (float64), below the kernel's float32 rounding; the
 * engine's mapping-error figures (and refine='auto') measure the kernel
 * as built.  The Newton work per pixel drops to a quarter.
 * LAT_A / LAT_B: the lattice points either side of each pixel of group g
 * (CW pixels), LAT_T its weight; generated from j 15 / 63 (j: the pixel's
 * column in the item), exact to float rounding.  -DNO_LATTICE: per pixel. */
#if REFINE > 0 && PPW == 64 && VW == 8 && (CW == 8 || CW == 16) && !defined(NO_LATTICE)
#define LATTICE 1
#if CW == 16
#define LAT_POS0 ((cf)(0.0f, 4.2f, 8.4f, 12.6f, 16.8f, 21.0f, 25.2f, 29.4f, 33.6f, 37.8f, 42.0f, 46.2f, 50.4f, 54.6f, 58.8f, 63.0f))
#define LAT_PICK(L, ...) __builtin_shufflevector(L##0, L##0, __VA_ARGS__)
#define LAT_A0 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3
#define LAT_B0 1, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4
#define LAT_T0 ((cf)(0.0f, 0.23809524f, 0.47619048f, 0.71428571f, 0.95238095f, 0.19047619f, 0.42857143f, 0.66666667f, 0.9047619f, 0.14285714f, 0.38095238f, 0.61904762f, 0.85714286f, 0.095238095f, 0.33333333f, 0.57142857f))
#define LAT_A1 3, 4, 4, 4, 4, 5, 5, 5, 5, 5, 6, 6, 6, 6, 7, 7
#define LAT_B1 4, 5, 5, 5, 5, 6, 6, 6, 6, 6, 7, 7, 7, 7, 8, 8
#define LAT_T1 ((cf)(0.80952381f, 0.047619048f, 0.28571429f, 0.52380952f, 0.76190476f, 0.0f, 0.23809524f, 0.47619048f, 0.71428571f, 0.95238095f, 0.19047619f, 0.42857143f, 0.66666667f, 0.9047619f, 0.14285714f, 0.38095238f))
#define LAT_A2 7, 7, 8, 8, 8, 8, 9, 9, 9, 9, 10, 10, 10, 10, 10, 11
#define LAT_B2 8, 8, 9, 9, 9, 9, 10, 10, 10, 10, 11, 11, 11, 11, 11, 12
#define LAT_T2 ((cf)(0.61904762f, 0.85714286f, 0.095238095f, 0.33333333f, 0.57142857f, 0.80952381f, 0.047619048f, 0.28571429f, 0.52380952f, 0.76190476f, 0.0f, 0.23809524f, 0.47619048f, 0.71428571f, 0.95238095f, 0.19047619f))
#define LAT_A3 11, 11, 11, 12, 12, 12, 12, 13, 13, 13, 13, 14, 14, 14, 14, 14
#define LAT_B3 12, 12, 12, 13, 13, 13, 13, 14, 14, 14, 14, 15, 15, 15, 15, 15
#define LAT_T3 ((cf)(0.42857143f, 0.66666667f, 0.9047619f, 0.14285714f, 0.38095238f, 0.61904762f, 0.85714286f, 0.095238095f, 0.33333333f, 0.57142857f, 0.80952381f, 0.047619048f, 0.28571429f, 0.52380952f, 0.76190476f, 1.0f))
#define FOR_GROUPS(M) M(0) M(1) M(2) M(3)
#else
#define LAT_POS0 ((cf)(0.0f, 4.2f, 8.4f, 12.6f, 16.8f, 21.0f, 25.2f, 29.4f))
#define LAT_POS1 ((cf)(33.6f, 37.8f, 42.0f, 46.2f, 50.4f, 54.6f, 58.8f, 63.0f))
#define LAT_PICK(L, ...) __builtin_shufflevector(L##0, L##1, __VA_ARGS__)
#define LAT_A0 0, 0, 0, 0, 0, 1, 1, 1
#define LAT_B0 1, 1, 1, 1, 1, 2, 2, 2
#define LAT_T0 ((cf)(0.0f, 0.23809524f, 0.47619048f, 0.71428571f, 0.95238095f, 0.19047619f, 0.42857143f, 0.66666667f))
#define LAT_A1 1, 2, 2, 2, 2, 3, 3, 3
#define LAT_B1 2, 3, 3, 3, 3, 4, 4, 4
#define LAT_T1 ((cf)(0.9047619f, 0.14285714f, 0.38095238f, 0.61904762f, 0.85714286f, 0.095238095f, 0.33333333f, 0.57142857f))
#define LAT_A2 3, 4, 4, 4, 4, 5, 5, 5
#define LAT_B2 4, 5, 5, 5, 5, 6, 6, 6
#define LAT_T2 ((cf)(0.80952381f, 0.047619048f, 0.28571429f, 0.52380952f, 0.76190476f, 0.0f, 0.23809524f, 0.47619048f))
#define LAT_A3 5, 5, 6, 6, 6, 6, 7, 7
#define LAT_B3 6, 6, 7, 7, 7, 7, 8, 8
#define LAT_T3 ((cf)(0.71428571f, 0.95238095f, 0.19047619f, 0.42857143f, 0.66666667f, 0.9047619f, 0.14285714f, 0.38095238f))
#define LAT_A4 7, 7, 8, 8, 8, 8, 9, 9
#define LAT_B4 8, 8, 9, 9, 9, 9, 10, 10
#define LAT_T4 ((cf)(0.61904762f, 0.85714286f, 0.095238095f, 0.33333333f, 0.57142857f, 0.80952381f, 0.047619048f, 0.28571429f))
#define LAT_A5 9, 9, 10, 10, 10, 10, 10, 11
#define LAT_B5 10, 10, 11, 11, 11, 11, 11, 12
#define LAT_T5 ((cf)(0.52380952f, 0.76190476f, 0.0f, 0.23809524f, 0.47619048f, 0.71428571f, 0.95238095f, 0.19047619f))
#define LAT_A6 11, 11, 11, 12, 12, 12, 12, 13
#define LAT_B6 12, 12, 12, 13, 13, 13, 13, 14
#define LAT_T6 ((cf)(0.42857143f, 0.66666667f, 0.9047619f, 0.14285714f, 0.38095238f, 0.61904762f, 0.85714286f, 0.095238095f))
#define LAT_A7 13, 13, 13, 14, 14, 14, 14, 14
#define LAT_B7 14, 14, 14, 15, 15, 15, 15, 15
#define LAT_T7 ((cf)(0.33333333f, 0.57142857f, 0.80952381f, 0.047619048f, 0.28571429f, 0.52380952f, 0.76190476f, 1.0f))
#define FOR_GROUPS(M) M(0) M(1) M(2) M(3) M(4) M(5) M(6) M(7)
#endif

/* the Newton correction at lattice chunk LAT_POS##n from column ub of row v */
#define LATTICE_CHUNK(n)                                                                   \
    cf lx##n, ly##n;                                                                       \
    {                                                                                      \
        const cf ax = (float)(ub - CXI) + (LAT_POS##n - CXF);                              \
        cf tx, ty, dx, dy;                                                                 \
        closed_form(ax, ay, &tx, &ty, &dx, &dy);                                           \
        cf nx = dx, ny = dy;                                                               \
        newton_steps(tx, ty, &nx, &ny);                                                    \
        lx##n = nx - dx;                                                                   \
        ly##n = ny - dy;                                                                   \
    }
#if CW == 16
#define LATTICE_DECL const float ay = (float)(v - CYI) - CYF; LATTICE_CHUNK(0)
#else
#define LATTICE_DECL const float ay = (float)(v - CYI) - CYF; LATTICE_CHUNK(0) LATTICE_CHUNK(1)
#endif
/* group g's offsets (bx, by): the closed form at its CW pixels (columns u)
 * plus the interpolated correction */
#define GROUP_OFFSET(g, u, bx, by)                                                         \
    {                                                                                      \
        const cf ax = CTO_F((u) - CXI) - CXF;                                              \
        cf tx, ty, dx, dy;                                                                 \
        closed_form(ax, ay, &tx, &ty, &dx, &dy);                                           \
        const cf xa = LAT_PICK(lx, LAT_A##g), xb = LAT_PICK(lx, LAT_B##g);                 \
        const cf ya = LAT_PICK(ly, LAT_A##g), yb = LAT_PICK(ly, LAT_B##g);                 \
        dx += xa + LAT_T##g * (xb - xa);                                                   \
        dy += ya + LAT_T##g * (yb - ya);                                                   \
        offsets(ax, ay, dx, dy, &bx, &by);                                                 \
    }
#endif
#endif /* INVERSE_KIND */

/* ------------------------------------------------------------- sampling */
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

/* One channel: select the taps from the pairs, border, Eq 2-2, convert. */
/* border mode (a kernel argument, uniform): 0 constant, 1 replicate */
#define BORDER_TAPS                                                  \
        if (border == 0) {                                           \
            t00 = m00 ? t00 : border_value;                          \
            t10 = m10 ? t10 : border_value;                          \
            t01 = m01 ? t01 : border_value;                          \
            t11 = m11 ? t11 : border_value;                          \
        }
#if DTYPE == 2
#define CONVERT_OUT(val) (val)
#else
/* round half up (floor(x + 0.5) for x >= -0.5), saturate */
#define CONVERT_OUT(val) TO_PIX(SAT_ROUND(val))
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

/* ------------------------------------------- x86 row windows (sample_store) */
/* Where the 8 lanes' interior taps lie in a short run of each of three rows,
 * the run is loaded whole and the taps are picked out of it by shuffles or
 * permutes instead of one load per lane: ROW_PSHUFB (SSSE3 pshufb: uint8
 * grey and RGB, uint16 grey), ROW_VPERMI2 (AVX-512VL vpermi2ps / vpermi2d:
 * float32 grey, uint8 RGBA).  Bit-identical to the per-lane loads, which
 * -DNO_ROW_WINDOWS selects everywhere (tests/test_engine.py builds both). */
#if VW == 8 && defined(__ENDIAN_LITTLE__) && defined(__has_builtin) && !defined(NO_ROW_WINDOWS)
#if defined(__SSSE3__)
#if __has_builtin(__builtin_ia32_pshufb128)
#define ROW_PSHUFB 1
#endif
#endif
#if defined(__AVX512VL__)
#if __has_builtin(__builtin_ia32_vpermi2varps256) && __has_builtin(__builtin_ia32_vpermi2vard256)
#define ROW_VPERMI2 1
#endif
#endif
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
/* The window test, in sample_store (interior only: cx = x0, cy0 = y0):
 * every lane's pair column within `span` pixels of the first lane's (wxlo),
 * every lane's top row wylo or wylo + 1 (wdy 0 or 1), and the three rows and
 * `room` columns from wxlo inside the image.  Declares wxlo, wylo, wdy,
 * wo = cx - wxlo and window (the test's result). */
#define ROW_WINDOW(span, room)                                                              \
    const int wxlo = LANE(cx, 0);                                                           \
    const int wylo = min(LANE(y0, 0), LANE(y0, 7));                                         \
    const vi wdy = y0 - wylo, wo = cx - wxlo;                                               \
    const int window = interior &                                                           \
        ALL_LANES((as_uint8(wo) <= (uint8)(span)) & (as_uint8(wdy) <= (uint8)(1u))) &      \
        (wylo + 2 <= H - 1) & (wxlo + (room) <= W)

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
    if (!interior) {
        const vi fin = (bx - bx == 0.0f) & (by - by == 0.0f);    /* finite */
        const vf lox = TO_F(-2 - u), hix = TO_F(W + 1 - u);
        const float loy = (float)(-2 - v), hiy = (float)(H + 1 - v);
        bx = fin ? bx : lox;
        by = fin ? by : (vf)(loy);
        bx = bx < lox ? lox : (bx > hix ? hix : bx);
        by = by < loy ? (vf)(loy) : (by > hiy ? (vf)(hiy) : by);
    }
    vi fx = TO_I(bx), fy = TO_I(by);                 /* floor without floor() */
    fx -= (bx < TO_F(fx)) ? 1 : 0;
    fy -= (by < TO_F(fy)) ? 1 : 0;
    const vf wx = bx - TO_F(fx), wy = by - TO_F(fy);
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

#if CHANNELS == 4 && DTYPE == 0 && defined(ROW_VPERMI2)
    /* uint8 RGBA, AVX-512VL: each RGBA pixel is one 32-bit int; 16 of them
     * (two 32-byte loads) per row for three rows from the first lane's pixel,
     * every lane's pair within 14 pixels of it; tap a and tap b of the 8
     * lanes are one two-source permute (vpermi2d) each per row.  Then the
     * planar path below.  Elsewhere the pixel-vector path. */
    ROW_WINDOW(14u, 16);
    const int rgba_window = window;
#else
    const int rgba_window = 0;
#endif
#if CHANNELS == 4 && VW > 1
    if (interior & !rgba_window) {
        /* RGBA in pixel-vector form: the two pixels of a lane pair are one
         * float8 (RGBA RGBA), so the channels need no transposing; each tap
         * is one aligned 4-element load. */
#define PIXPAIR(p) convert_float8((XCAT2(PIXNAME, 8))(*(__global const pix4 *)(p), \
                                                       *(__global const pix4 *)((p) + 4)))
#define LANE_PAIR(j, i0, i1)                                                            \
        float8 o##j;                                                                    \
        {                                                                               \
            const float8 f0a = PIXPAIR(src + LANE(I0, i0)), f0b = PIXPAIR(src + LANE(I0, i1)); \
            const float8 f1a = PIXPAIR(src + LANE(I1, i0)), f1b = PIXPAIR(src + LANE(I1, i1)); \
            const float8 a0 = (float8)(f0a.lo, f0b.lo), b0 = (float8)(f0a.hi, f0b.hi); \
            const float8 a1 = (float8)(f1a.lo, f1b.lo), b1 = (float8)(f1a.hi, f1b.hi); \
            const float8 wx8 = (float8)((float4)(LANE(wx, i0)), (float4)(LANE(wx, i1)));  \
            const float8 wy8 = (float8)((float4)(LANE(wy, i0)), (float4)(LANE(wy, i1)));  \
            const float8 top = a0 + wx8 * (b0 - a0), bot = a1 + wx8 * (b1 - a1);       \
            o##j = top + wy8 * (bot - top);                                             \
        }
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
#ifdef ROW_PSHUFB
        /* x86 (SSSE3): the 8 lanes' taps usually lie in a 16-byte window of
         * each of at most three rows (wylo .. wylo + 2, starting at the first
         * lane's column wxlo): one unaligned 16-byte load per row and one
         * byte shuffle (pshufb) per row give all 16 taps of the row, instead
         * of 16 scalar loads.  Where the lanes' columns span more than 15
         * bytes, their rows more than two, or a window would leave the
         * image, the per-lane loads below are used.  Interior only (no
         * clamping there: cx = x0, cy0 = y0).  Measured on an AVX-512 Xeon,
         * 1080p gray8: about 15 % off the kernel time. */
        ROW_WINDOW(14u, 16);
        if (window) {
            const uchar8 ia = convert_uchar8(wo);
            const uchar16 idx = (uchar16)(ia, ia + (uchar8)(1));
            __global const pix_t *row = src + wylo * W + wxlo;
            const uchar16 s0 = PSHUFB(W16AT(row), idx);
            const uchar16 s1 = PSHUFB(W16AT(row + W), idx);
            const uchar16 s2 = PSHUFB(W16AT(row + 2 * W), idx);
            const char8 down = convert_char8(wdy != 0);     /* the lane's top row is wylo + 1 */
            A0_0 = TO_F(convert_int8(select(s0.lo, s1.lo, down)));
            B0_0 = TO_F(convert_int8(select(s0.hi, s1.hi, down)));
            A1_0 = TO_F(convert_int8(select(s1.lo, s2.lo, down)));
            B1_0 = TO_F(convert_int8(select(s1.hi, s2.hi, down)));
        } else
#endif
        {
#define PAIRS(i) LANE(P0, i) = U16AT(src + LANE(I0, i)); LANE(P1, i) = U16AT(src + LANE(I1, i));
        FOR_LANES(PAIRS)
        A0_0 = BYTE_F(P0, 0); B0_0 = BYTE_F(P0, 1); A1_0 = BYTE_F(P1, 0); B1_0 = BYTE_F(P1, 1);
        }
#elif CHANNELS == 3
        vi X0, Y0, X1, Y1;                           /* R0 G0 B0 R1 | G1 B1 */
#ifdef ROW_PSHUFB
        /* RGB: as the gray8 windows, 32 bytes (two 16-byte loads) of each of
         * three rows from the first lane's pixel; for each channel one
         * 16-byte result (tap a of the 8 lanes | tap b) from two shuffles,
         * one per half (an index with its high bit set gives 0 in pshufb).
         * Needs every lane's pair within 8 pixels of the first's (its last
         * byte 3 * 8 + 5 < 32), and 11 pixels (33 bytes) of the row. */
        ROW_WINDOW(8u, 11);
        if (window) {
            const uchar8 b3 = convert_uchar8(3 * wo);
            const uchar16 i0 = (uchar16)(b3, b3 + (uchar8)(3));
            const uchar16 i1 = i0 + (uchar16)(1), i2 = i0 + (uchar16)(2);
            HALVES(i0, l0, h0) HALVES(i1, l1, h1) HALVES(i2, l2, h2)
            __global const pix_t *row = src + (wylo * W + wxlo) * 3;
#define ROW3(n, p) const uchar16 wl##n = W16AT(p), wh##n = W16AT((p) + 16);                    \
            const uchar16 rw##n##c0 = PSHUFB(wl##n, l0) | PSHUFB(wh##n, h0);                     \
            const uchar16 rw##n##c1 = PSHUFB(wl##n, l1) | PSHUFB(wh##n, h1);                     \
            const uchar16 rw##n##c2 = PSHUFB(wl##n, l2) | PSHUFB(wh##n, h2);
            ROW3(0, row) ROW3(1, row + 3 * W) ROW3(2, row + 6 * W)
#undef ROW3
            const char16 down = as_char16((uchar16)(convert_uchar8(wdy != 0),
                                                    convert_uchar8(wdy != 0)));
#define TAPS(c) { const uchar16 t = select(rw0c##c, rw1c##c, down), u = select(rw1c##c, rw2c##c, down); \
                  A0_##c = TO_F(convert_int8(t.lo)); B0_##c = TO_F(convert_int8(t.hi));            \
                  A1_##c = TO_F(convert_int8(u.lo)); B1_##c = TO_F(convert_int8(u.hi)); }
            TAPS(0) TAPS(1) TAPS(2)
#undef TAPS
        } else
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
#ifdef ROW_VPERMI2
        if (rgba_window) {
            typedef struct __attribute__((packed)) { int8 v; } i256_unaligned;
#define I8AT(p) (((__global const i256_unaligned *)(p))->v)
            __global const int *wrow = (__global const int *)(src + (wylo * W + wxlo) * 4);
            const vi wo1 = wo + 1;
#define ROWI(n, p) const vi wl##n = I8AT(p), wh##n = I8AT((p) + 8);                           \
            const vi ta##n = __builtin_ia32_vpermi2vard256(wl##n, wo, wh##n);                 \
            const vi tb##n = __builtin_ia32_vpermi2vard256(wl##n, wo1, wh##n);
            ROWI(0, wrow) ROWI(1, wrow + W) ROWI(2, wrow + 2 * W)
#undef ROWI
#undef I8AT
            const vi down = wdy != 0;
            X0 = select(ta0, ta1, down); Y0 = select(tb0, tb1, down);
            X1 = select(ta1, ta2, down); Y1 = select(tb1, tb2, down);
#if defined(__AVX512F__) && !defined(NO_WIDE_RGBA)
            /* AVX-512: Eq 2-2 in pixel-vector form, four interleaved RGBA
             * pixels per float16 (one zmm), the weights repeated per
             * channel: no channel split, and the result is already
             * interleaved (two 16-byte stores).  The same float operations
             * per value as the planar path, so the same bytes. */
#define WIDE_HALF(half, wsel)                                                               \
            {                                                                               \
                const float16 a0 = convert_float16(as_uchar16(X0.half)), b0 = convert_float16(as_uchar16(Y0.half)); \
                const float16 a1 = convert_float16(as_uchar16(X1.half)), b1 = convert_float16(as_uchar16(Y1.half)); \
                const float16 wx16 = wx.wsel, wy16 = wy.wsel;                              \
                const float16 top = a0 + wx16 * (b0 - a0), bot = a1 + wx16 * (b1 - a1);   \
                const float16 r = top + wy16 * (bot - top) + 0.5f;                          \
                typedef struct __attribute__((packed)) { uchar16 v; } u128_store;           \
                ((__global u128_store *)(q + (wsel##_OFF)))->v =                            \
                    convert_uchar16(r < 0.0f ? 0.0f : (r > MAXV ? MAXV : r));               \
            }
#define s0000111122223333_OFF 0
#define s4444555566667777_OFF 16
            WIDE_HALF(lo, s0000111122223333)
            WIDE_HALF(hi, s4444555566667777)
#undef WIDE_HALF
#undef s0000111122223333_OFF
#undef s4444555566667777_OFF
            return;
#endif
        } else
#endif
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
#elif DTYPE == 1 && CHANNELS == 1 && defined(ROW_PSHUFB)
    /* uint16 grey: the row windows of the uint8 path with 2-byte pixels:
     * 32 bytes per row from the first lane's pixel, every lane's pair within
     * 14 pixels of it; tap a and tap b of the 8 lanes are one 16-byte result
     * each (two shuffles: one per half of the window). */
    ROW_WINDOW(14u, 16);
    if (window) {
        /* byte k of lane j's pixel o_j: 2 o_j + k; tap b: + 2 */
        const uchar8 b2 = convert_uchar8(2 * wo);
        const uchar16 ia = (uchar16)(b2, b2 + (uchar8)(1)).s08192a3b4c5d6e7f;
        const uchar16 ib = ia + (uchar16)(2);
        HALVES(ia, la, ha) HALVES(ib, lb, hb)
        __global const uchar *row = (__global const uchar *)(src + wylo * W + wxlo);
#define ROW2(n, p) const uchar16 wl##n = W16AT(p), wh##n = W16AT((p) + 16);                    \
        const uchar16 ta##n = PSHUFB(wl##n, la) | PSHUFB(wh##n, ha);                           \
        const uchar16 tb##n = PSHUFB(wl##n, lb) | PSHUFB(wh##n, hb);
        ROW2(0, row) ROW2(1, row + 2 * W) ROW2(2, row + 4 * W)
#undef ROW2
        const short8 down = convert_short8(wdy != 0);
        A0_0 = TO_F(convert_int8(select(as_ushort8(ta0), as_ushort8(ta1), down)));
        B0_0 = TO_F(convert_int8(select(as_ushort8(tb0), as_ushort8(tb1), down)));
        A1_0 = TO_F(convert_int8(select(as_ushort8(ta1), as_ushort8(ta2), down)));
        B1_0 = TO_F(convert_int8(select(as_ushort8(tb1), as_ushort8(tb2), down)));
    } else
    {
        FOR_LANES(GATHER)
    }
#elif DTYPE == 2 && CHANNELS == 1 && defined(ROW_VPERMI2)
    /* float32 grey, AVX-512VL: 16 floats (two 32-byte loads) of each of three
     * rows from the first lane's pixel, every lane's pair within 14 pixels of
     * it; tap a and tap b of the 8 lanes are one two-source permute each
     * (vpermi2ps) per row. */
    ROW_WINDOW(14u, 16);
    if (window) {
        typedef struct __attribute__((packed)) { float8 v; } f256_unaligned;
#define F8AT(p) (((__global const f256_unaligned *)(p))->v)
        __global const float *row = src + wylo * W + wxlo;
        const vi o1 = wo + 1;
#define ROWF(n, p) const float8 wl##n = F8AT(p), wh##n = F8AT((p) + 8);                        \
        const float8 ta##n = __builtin_ia32_vpermi2varps256(wl##n, wo, wh##n);                 \
        const float8 tb##n = __builtin_ia32_vpermi2varps256(wl##n, o1, wh##n);
        ROWF(0, row) ROWF(1, row + W) ROWF(2, row + 2 * W)
#undef ROWF
#undef F8AT
        const vi down = wdy != 0;
        A0_0 = select(ta0, ta1, down);
        B0_0 = select(tb0, tb1, down);
        A1_0 = select(ta1, ta2, down);
        B1_0 = select(tb1, tb2, down);
    } else
    {
        FOR_LANES(GATHER)
    }
#else
    FOR_LANES(GATHER)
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
#if VW > 1
    if ((first & (VW - 1)) == 0) {                   /* aligned: one vector store */
        ((__global vpix_u *)q)->v = R;
        return;
    }
#endif
#define STORE(i) q[i] = LANE(R, i);
    FOR_LANES(STORE)
#undef STORE
#elif CHANNELS == 4
#if DTYPE == 0 && VW == 8 && defined(ROW_PSHUFB)
    /* uint8 RGBA, x86: the 32 interleaved bytes from R | G and B | A by two
     * shuffles each, two 16-byte stores */
    {
        const uchar16 rg = (uchar16)(R, G), ba = (uchar16)(B, A);
        const uchar16 i0 = (uchar16)(0, 8, 128, 128, 1, 9, 128, 128, 2, 10, 128, 128, 3, 11, 128, 128);
        const uchar16 i1 = (uchar16)(128, 128, 0, 8, 128, 128, 1, 9, 128, 128, 2, 10, 128, 128, 3, 11);
        const uchar16 four = (uchar16)(4);
        typedef struct __attribute__((packed)) { uchar16 v; } u128_store;
        ((__global u128_store *)q)->v = PSHUFB(rg, i0) | PSHUFB(ba, i1);
        ((__global u128_store *)(q + 16))->v = PSHUFB(rg, i0 + (i0 < (uchar16)(128) ? four : (uchar16)(0))) |
                                               PSHUFB(ba, i1 + (i1 < (uchar16)(128) ? four : (uchar16)(0)));
        return;
    }
#endif
#define STORE(i) *(__global pix4 *)(q + 4 * i) = (pix4)(LANE(R, i), LANE(G, i), LANE(B, i), LANE(A, i));
    FOR_LANES(STORE)
#undef STORE
#else
#if VW > 1
#if DTYPE == 0 && VW == 8 && defined(ROW_PSHUFB)
    /* uint8 RGB, x86: the 24 interleaved bytes from R | G and B by two
     * shuffles each (0x80: a zero byte), one 16-byte and one 8-byte store */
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
        return;
    }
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
#define STORE(i) q[3 * i] = LANE(R, i); q[3 * i + 1] = LANE(G, i); q[3 * i + 2] = LANE(B, i);
    FOR_LANES(STORE)
#undef STORE
#endif
}

/* ------------------------------------ 16-lane grey sampler (AVX-512BW) */
/* Where the coordinates are 16 lanes (CW 16: AVX-512), grey frames whose 16
 * lanes are all interior and whose taps lie in a 32-pixel window of each of
 * three rows are sampled in one pass on zmm registers: the floor, weights,
 * Eq 2-2 and the conversion on 16 lanes at once, and the 64 taps from three
 * row loads and three permutes (uint8 / uint16: vpermw on the row widened to
 * 32 16-bit values, a and b of each lane in its 32 bits; float32: two
 * vpermi2ps per row).
 * The same float operations per value as sample_store, so the same output
 * (tests/test_engine.py builds -DNO_WIDE_SAMPLER); the rest (edges, lanes
 * whose taps spread wider) goes through sample_store, 8 lanes at a time. */
#if CW == 16 && defined(__AVX512BW__) && defined(__AVX512DQ__) && defined(__has_builtin) && \
    defined(__ENDIAN_LITTLE__) && !defined(NO_WIDE_SAMPLER)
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
/* the window: every lane's pair within WSPAN pixels of the first lane's, and
 * WROOM pixels of each row from there (uint8 RGB: 64 bytes, 21 pixels) */
#if CHANNELS == 3
#define WSPAN 19u
#define WROOM 22
#else
#define WSPAN 30u
#define WROOM 32
#endif
#ifdef WIDE_SAMPLER
/* IN_RANGE_ROUND: the integer results are rounded half up, as SAT_ROUND,
 * without its clamp, which cannot bind here: every sample is interior, its
 * weights lie in [0, 1) (bx - floor(bx), exact) and its taps are integers
 * whose differences are exact in float32, so each lerp a + w (b - a),
 * rounded once or twice, lies between a and b, and the result within
 * [0, MAXV]; + 0.5 and truncation is then floor(x + 0.5). */
typedef short w32s __attribute__((vector_size(64)));
typedef ushort w32us __attribute__((vector_size(64)));
#if DTYPE == 0
typedef uchar w32pix __attribute__((vector_size(32)));
#elif DTYPE == 1
typedef short w32pix __attribute__((vector_size(64)));     /* the same 16 bits */
#else
typedef float w32pix __attribute__((vector_size(128)));
#endif
typedef struct __attribute__((packed)) { w32pix v; } w32pix_u;
typedef struct __attribute__((packed)) { XCAT2(PIXNAME, 16) v; } v16pix_u;

/* all 16 lanes of a comparison set: one vpmovd2m to a mask register (the
 * comparison's own mask, once LLVM folds it) rather than a narrowing and a
 * 64-bit test of each half */
typedef int w16i __attribute__((vector_size(64)));
typedef float w16f __attribute__((vector_size(64)));
#ifdef NO_ALL16
#define ALL16(m) (ALL_LANES((m).lo) & ALL_LANES((m).hi))
#else
#define ALL16(m) (__builtin_ia32_cvtd2mask512((w16i)(m)) == (unsigned short)0xFFFF)
#endif
/* the taps of a lane from its 32 bits (a: low 16, b: high 16), as floats */
#define TAP_A(t) __builtin_convertvector(as_int16((t) & 0xFFFFu), float16)
#define TAP_B(t) __builtin_convertvector(as_int16((t) >> 16), float16)

/* Returns 1 where it sampled and stored the 16 pixels from column ub of row
 * v (at offsets bx, by), 0 where sample_store must. */
INLINE int sample16(__global const pix_t *restrict src, __global pix_t *restrict dst,
                    const int W, const int H, const int16 u, const int v, const int ub,
                    const float16 bx, const float16 by)
{
    const int16 in = (bx >= convert_float16(-u)) & (bx < convert_float16(W - 1 - u)) &
                     (by >= (float)(-v)) & (by < (float)(H - 1 - v));
    if (!ALL16(in))
        return 0;
#ifndef NO_VFLOOR
    /* floor by vrndscaleps (OpenCL's floor() measured 10-13 % slower than the
     * compare-and-subtract of -DNO_VFLOOR, this 1-6 % faster); the weights
     * below reuse it */
    const float16 flx = __builtin_ia32_rndscaleps_mask((w16f)bx, 1, (w16f)bx, (unsigned short)0xFFFF, 4);
    const float16 fly = __builtin_ia32_rndscaleps_mask((w16f)by, 1, (w16f)by, (unsigned short)0xFFFF, 4);
    const int16 fx = __builtin_convertvector(flx, int16), fy = __builtin_convertvector(fly, int16);
#else
    int16 fx = __builtin_convertvector(bx, int16), fy = __builtin_convertvector(by, int16);
    fx -= (bx < __builtin_convertvector(fx, float16)) ? 1 : 0;        /* floor */
    fy -= (by < __builtin_convertvector(fy, float16)) ? 1 : 0;
    const float16 flx = __builtin_convertvector(fx, float16), fly = __builtin_convertvector(fy, float16);
#endif
    const int16 x0 = u + fx, y0 = v + fy;
    const int wxlo = x0.s0, wylo = min(y0.s0, y0.sf);
    const int16 wo = x0 - wxlo, wdy = y0 - wylo;
    const int16 ok = (as_uint16(wo) <= (uint16)(WSPAN)) & (as_uint16(wdy) <= (uint16)(1u));
    if (!(ALL16(ok) & (wylo + 2 <= H - 1) & (wxlo + WROOM <= W)))
        return 0;
    const float16 wx = bx - flx, wy = by - fly;
    __global const pix_t *row = src + (wylo * W + wxlo) * CHANNELS;
    const int16 down = wdy != 0;                     /* the lane's top row is wylo + 1 */
#ifndef NO_PREFETCH
    /* the same window two rows further down, which the output row after next
     * reads (the source rows under an output row curve with the lens, and
     * the hardware prefetcher misses them): measured about 10 % off uint8
     * RGBA and 4 % off grey at 1080p.  A prefetch never faults; the test
     * skips the useless ones past the last row. */
    if (wylo + 4 < H) {
        __global const uchar *pf = (__global const uchar *)(row + 4 * W * CHANNELS);
        __builtin_prefetch(pf);
        __builtin_prefetch(pf + WROOM * CHANNELS * sizeof(pix_t) - 1);
    }
#endif
#if CHANNELS == 4
    /* uint8 RGBA: each pixel one 32-bit int, 32 of them (two zmm) per row;
     * tap a and tap b of the 16 lanes one vpermi2d each per row.  Then Eq 2-2
     * per channel on the 16 lanes (a channel is a byte of each int: shift,
     * mask, convert), and the four results packed back into the ints, one
     * 64-byte store: measured 10-14 % faster than four pixels per float16
     * with the weights repeated per channel (fewer shuffles). */
    typedef struct __attribute__((packed)) { int16 v; } i512_u;
    const int16 ia = wo, ib = wo + 1;
#define ROWI(n, p) const int16 lo##n = ((__global const i512_u *)(p))->v,                      \
                               hi##n = ((__global const i512_u *)((p) + 64))->v;             \
    const int16 a##n = __builtin_ia32_vpermi2vard512(lo##n, ia, hi##n);                         \
    const int16 b##n = __builtin_ia32_vpermi2vard512(lo##n, ib, hi##n);
    ROWI(0, row) ROWI(1, row + 4 * W) ROWI(2, row + 8 * W)
#undef ROWI
    const int16 X0 = select(a0, a1, down), Y0 = select(b0, b1, down);
    const int16 X1 = select(a1, a2, down), Y1 = select(b1, b2, down);
    __global uchar *q = dst + (v * W + ub) * 4;
    {
        const uint16 UX0 = as_uint16(X0), UY0 = as_uint16(Y0), UX1 = as_uint16(X1), UY1 = as_uint16(Y1);
#define CHB(X, k) __builtin_convertvector(((X) >> (8 * (k))) & 0xFFu, float16)
#define PCH(k) uint16 o##k;                                                                    \
        {                                                                                      \
            const float16 a0 = CHB(UX0, k), b0 = CHB(UY0, k), a1 = CHB(UX1, k), b1 = CHB(UY1, k); \
            const float16 tp = a0 + wx * (b0 - a0), bt = a1 + wx * (b1 - a1);                   \
            o##k = __builtin_convertvector(tp + wy * (bt - tp) + 0.5f, uint16); /* IN_RANGE_ROUND */ \
        }
        PCH(0) PCH(1) PCH(2) PCH(3)
#undef PCH
#undef CHB
        typedef struct __attribute__((packed)) { uint16 v; } u512_u;
        ((__global u512_u *)q)->v = o0 | (o1 << 8) | (o2 << 16) | (o3 << 24);
    }
#elif CHANNELS == 3
    /* uint8 RGB: 64 bytes of each row widened to 64 16-bit values (two
     * zmm); per channel one vpermi2w per row gives tap a and tap b of each
     * of the 16 lanes (the two halves of its 32 bits).  Eq 2-2 per channel,
     * the results packed as R | G << 8 | B << 16 per lane and squeezed to 48
     * bytes by two shuffles (32- and 16-byte stores). */
    typedef uchar w64uc __attribute__((vector_size(64)));
    typedef struct __attribute__((packed)) { w64uc v; } w64uc_u;
    const int16 w3 = 3 * wo;
    /* word 2k: tap a of lane k, word 2k + 1: its tap b, so each 32-bit lane
     * holds its own pair and splits by a mask and a shift (two ALU ops, not
     * the two widening shuffles and the extract of a tap-a | tap-b layout) */
    const w32s i0 = (w32s)(w3 | ((w3 + 3) << 16));
    const w32s i1 = i0 + (short)1, i2 = i0 + (short)2;
    const w32s dn = (w32s)down;
#define ROW3(n, p) const w64uc rb##n = ((__global const w64uc_u *)(p))->v;                        \
    const w32s lo##n = __builtin_convertvector(__builtin_shufflevector(rb##n, rb##n,             \
        0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23,     \
        24, 25, 26, 27, 28, 29, 30, 31), w32s);                                                   \
    const w32s hi##n = __builtin_convertvector(__builtin_shufflevector(rb##n, rb##n,             \
        32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53,   \
        54, 55, 56, 57, 58, 59, 60, 61, 62, 63), w32s);
    ROW3(0, row) ROW3(1, row + 3 * W) ROW3(2, row + 6 * W)
#undef ROW3
#define CH3(c) uint16 o##c;                                                                       \
    {                                                                                             \
        const w32s r0 = __builtin_ia32_vpermi2varhi512(lo0, i##c, hi0);                           \
        const w32s r1 = __builtin_ia32_vpermi2varhi512(lo1, i##c, hi1);                           \
        const w32s r2 = __builtin_ia32_vpermi2varhi512(lo2, i##c, hi2);                           \
        const uint16 top = as_uint16(r0 ^ ((r0 ^ r1) & dn)), bot = as_uint16(r1 ^ ((r1 ^ r2) & dn)); \
        const float16 a0 = TAP_A(top), b0 = TAP_B(top), a1 = TAP_A(bot), b1 = TAP_B(bot);         \
        const float16 tp = a0 + wx * (b0 - a0), bt = a1 + wx * (b1 - a1);                          \
        o##c = __builtin_convertvector(tp + wy * (bt - tp) + 0.5f, uint16);  /* IN_RANGE_ROUND */ \
    }
    CH3(0) CH3(1) CH3(2)
#undef CH3
    const uint16 packed = o0 | (o1 << 8) | (o2 << 16);
#ifndef NO_RGB_PACK2
    /* to 48 bytes in two shuffles: within each 16-byte lane the four pixels'
     * 12 bytes to its front (vpshufb), then the four 12-byte runs together
     * as dwords (vpermd) -- measured 5-10 % off rgb8 at 1080p against the one
     * cross-lane byte shuffle, which AVX-512BW without VBMI lowers to about
     * a dozen extracts, shuffles and blends */
    typedef char w64c __attribute__((vector_size(64)));
    const w64c inlane = {0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, 3, 7, 11, 15,
                         0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, 3, 7, 11, 15,
                         0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, 3, 7, 11, 15,
                         0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, 3, 7, 11, 15};
    const w16i runs = {0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, 3, 7, 11, 15};
    w64c front = __builtin_ia32_pshufb512((w64c)packed, inlane);
    __asm__("" : "+v"(front));    /* keeps LLVM from merging the two shuffles back */
    const w64uc o48 = (w64uc)__builtin_ia32_permvarsi512((w16i)front, runs);
#else
    const w64uc pb = (w64uc)packed;
    const w64uc o48 = __builtin_shufflevector(pb, pb,
        0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, 16, 17, 18, 20, 21, 22, 24, 25, 26, 28, 29, 30,
        32, 33, 34, 36, 37, 38, 40, 41, 42, 44, 45, 46, 48, 49, 50, 52, 53, 54, 56, 57, 58, 60, 61, 62,
        -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1);
#endif
    typedef uchar w32uc __attribute__((vector_size(32)));
    typedef struct __attribute__((packed)) { w32uc v; } w32uc_u;
    typedef uchar w16uc __attribute__((vector_size(16)));
    typedef struct __attribute__((packed)) { w16uc v; } w16uc_u;
    __global uchar *q = dst + (v * W + ub) * 3;
    ((__global w32uc_u *)q)->v = __builtin_shufflevector(o48, o48,
        0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23,
        24, 25, 26, 27, 28, 29, 30, 31);
    ((__global w16uc_u *)(q + 32))->v = __builtin_shufflevector(o48, o48,
        32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47);
#elif DTYPE == 2
    const int16 ia = wo, ib = wo + 1;
#define ROWF(n, p) const float16 lo##n = ((__global const v16pix_u *)(p))->v,                   \
                                 hi##n = ((__global const v16pix_u *)((p) + 16))->v;          \
    const float16 a##n = __builtin_ia32_vpermi2varps512(lo##n, ia, hi##n);                      \
    const float16 b##n = __builtin_ia32_vpermi2varps512(lo##n, ib, hi##n);
    ROWF(0, row) ROWF(1, row + W) ROWF(2, row + 2 * W)
#undef ROWF
    const float16 t00 = select(a0, a1, down), t10 = select(b0, b1, down);
    const float16 t01 = select(a1, a2, down), t11 = select(b1, b2, down);
#else
    /* the row widened to 32 16-bit values; idx: word 2k tap a of lane k, word
     * 2k + 1 its tap b (each 32-bit lane splits by a mask and a shift, as RGB) */
    const w32s idx = (w32s)(wo | ((wo + 1) << 16));
#if DTYPE == 0
#define ROWW(p) __builtin_convertvector(((__global const w32pix_u *)(p))->v, w32s)
#else
#define ROWW(p) (((__global const w32pix_u *)(p))->v)
#endif
    const w32us r0 = (w32us)__builtin_ia32_permvarhi512(ROWW(row), idx);
    const w32us r1 = (w32us)__builtin_ia32_permvarhi512(ROWW(row + W), idx);
    const w32us r2 = (w32us)__builtin_ia32_permvarhi512(ROWW(row + 2 * W), idx);
#undef ROWW
    const w32s dn = (w32s)down;
    const uint16 top = as_uint16((w32s)r0 ^ (((w32s)r0 ^ (w32s)r1) & dn));   /* down ? r1 : r0 */
    const uint16 bot = as_uint16((w32s)r1 ^ (((w32s)r1 ^ (w32s)r2) & dn));
    const float16 t00 = TAP_A(top), t10 = TAP_B(top), t01 = TAP_A(bot), t11 = TAP_B(bot);
#endif
#if CHANNELS == 1
    const float16 tp = t00 + wx * (t10 - t00);
    const float16 bt = t01 + wx * (t11 - t01);
    const float16 val = tp + wy * (bt - tp);
    __global pix_t *q = dst + v * W + ub;
#if DTYPE == 2
    ((__global v16pix_u *)q)->v = val;
#else
    ((__global v16pix_u *)q)->v = __builtin_convertvector(val + 0.5f, XCAT2(PIXNAME, 16));   /* IN_RANGE_ROUND */
#endif
#endif /* CHANNELS == 1 */
    return 1;
}
#undef TAP_A
#undef TAP_B
#endif

/* ---------------------------------------------------------------- kernels */

/* Work items past the edge (the global size is rounded up to whole
 * work-groups) redo the last pixels of the row / the last row and store the
 * same values: no branches. */
#define ROW_AND_COLUMNS                                         \
    const int v0 = get_global_id(1);                            \
    const int v = v0 < H ? v0 : H - 1;                          \
    const int ub0 = (int)get_global_id(0) * PPW;                \
    const int ub = ub0 > W - PPW ? W - PPW : ub0

/* VW pixels from column ub at offsets (bx, by): the common case first, every
 * lane's 2x2 neighbourhood inside (NaN: not) */
#define SAMPLE_VW(uu, ubb, bxx, byy)                                                         \
    {                                                                                        \
        const vi in = (bxx >= TO_F(-(uu))) & (bxx < TO_F(W - 1 - (uu))) &                    \
                      (byy >= (float)(-v)) & (byy < (float)(H - 1 - v));                     \
        if (ALL_LANES(in))                                                                   \
            sample_store(src, dst, W, H, border, border_value, uu, v, ubb, bxx, byy, 1);     \
        else                                                                                 \
            sample_store(src, dst, W, H, border, border_value, uu, v, ubb, bxx, byy, 0);     \
    }

/* CW pixels from column ug of row v, at offsets (bx, by) */
#if CW == VW
#define SAMPLE_CW(u, ug, bx, by) SAMPLE_VW(u, ug, bx, by)
#else
#ifdef WIDE_SAMPLER
#define SAMPLE16(u, ug, bx, by) if (!sample16(src, dst, W, H, u, v, ug, bx, by))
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
#ifdef LATTICE
#define COORDINATE_GROUPS(PER_GROUP)                                                         \
    LATTICE_DECL                                                                             \
    FOR_GROUPS(PER_GROUP##_LAT)
#define LAT_GROUP(g, PER_GROUP)                                                              \
    {                                                                                        \
        const int ug = ub + (g) * CW;                                                        \
        const ci u = ug + CLANES;                                                            \
        cf bx, by;                                                                           \
        GROUP_OFFSET(g, u, bx, by)                                                           \
        PER_GROUP(u, ug, bx, by)                                                             \
    }
#else
#define COORDINATE_GROUPS(PER_GROUP)                                                         \
    for (int h = 0; h < PPW; h += CW) {                                                      \
        const int ug = ub + h;                                                               \
        const ci u = ug + CLANES;                                                            \
        cf bx, by;                                                                           \
        source_offset(u, v, &bx, &by);                                                       \
        PER_GROUP(u, ug, bx, by)                                                             \
    }
#endif
#define SAMPLE_CW_LAT(g) LAT_GROUP(g, SAMPLE_CW)

/* Undistort one image: dst (H x W x CHANNELS) from src (same size, W >= max(2, PPW)).
 * border: 0 constant (taps outside take border_value), 1 replicate. */
__kernel void KNAME(DTNAME, CHANNELS)(__global const pix_t *restrict src,
                                      __global pix_t *restrict dst,
                                      const int W, const int H,
                                      const int border, const float border_value)
{
    ROW_AND_COLUMNS;
    COORDINATE_GROUPS(SAMPLE_CW)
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
