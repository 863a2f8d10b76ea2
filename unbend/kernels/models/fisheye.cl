/* The fisheye families (INVERSE_KIND 3): Kannala-Brandt (FISH_FAMILY 0) and
 * division (FISH_FAMILY 1), with the angular gain g(phi) of thesis Eq 6-1
 * (FISH_GAIN, models/gain.cl) on the radial part and Brown's P1 P2 on top,
 * in portable OpenCL C: the closed-form inverse and the forward model's
 * terms for the Newton steps (newton.cl drives them; README.md).
 * NumPy twin: unbend/calib/fisheye.py (FisheyeInverse.apply,
 * FisheyeModel.apply_with_jacobian_parts); host constants:
 * codegen.fisheye_defines.
 *
 * Normalised coordinates (X, Y) = (p - c) / L, L = LEN (half the frame
 * diagonal).  Forward, u = (X^2 + Y^2) FISH_Q with FISH_Q = (L / length)^2
 * (length: the focal length f, or the division model's norm):
 *   Kannala-Brandt: P(u) = 1 + c1 u + c2 u^2 + ...,  theta = sqrt(u) P,
 *                   S = tan(theta) / sqrt(u)  (= P tan(theta) / theta)
 *   division:       D(u) = 1 + c1 u + ...,  S = 1 / D
 *   displacement    g(phi) (X, Y) (S - 1) + tangential(P1 L, P2 L)
 * (g = 1 without a gain).  Where the correction is undefined (theta >= pi/2, P <= 0; D <= 0) the
 * terms are NaN, and so is the source position (the border value).
 * Inverse (closed form), r = |(x, y)|:
 *   Kannala-Brandt: w = r FINV_W (= ru / f), t = atan(w),
 *                   ratio = (t / w)(1 + m1 t^2 + ...)
 *   division:       v2 = r^2 FINV_W^2, ratio = 2 / (1 + sqrt(1 - 4 FINV_BASE v2))
 *                                              (1 + m1 v2 + ...)
 *   displacement    (x, y) (ratio - 1)
 * The closed form has no gain (nor tangential terms): the Newton steps on
 * the forward model correct for them (refine='auto' measures how many).
 */
#if INVERSE_KIND == 3
#define NEWTON_MODEL 1

#ifndef FISH_FAMILY
#define FISH_FAMILY 0
#endif
#ifndef FISH_Q
#define FISH_Q 1.0f
#endif
#ifndef FISH_NC
#define FISH_NC 0
#endif
#ifndef FISH_C1
#define FISH_C1 0.0f
#endif
#ifndef FISH_C2
#define FISH_C2 0.0f
#endif
#ifndef FISH_C3
#define FISH_C3 0.0f
#endif
#ifndef FISH_C4
#define FISH_C4 0.0f
#endif
#ifndef FISH_C5
#define FISH_C5 0.0f
#endif
#ifndef FISH_C6
#define FISH_C6 0.0f
#endif
#ifndef FISH_NT
#define FISH_NT 0
#endif
#ifndef FISH_P1
#define FISH_P1 0.0f
#endif
#ifndef FISH_P2
#define FISH_P2 0.0f
#endif
#ifndef FISH_GAIN
#define FISH_GAIN 0          /* codegen.GAIN_CODES: 0 none, 1 conic, 2 zero-order, 3 first-order, 4 sine */
#endif
#ifndef FISH_GA
#define FISH_GA 0.0f
#endif
#ifndef FISH_GB
#define FISH_GB 1.0f
#endif
#ifndef FISH_GC
#define FISH_GC 1.0f
#endif
#ifndef FISH_GALPHA
#define FISH_GALPHA 0.0f
#endif
#ifndef FISH_GCA
#define FISH_GCA 1.0f
#endif
#ifndef FISH_GSA
#define FISH_GSA 0.0f
#endif
#ifndef FINV_W
#define FINV_W 1.0f
#endif
#ifndef FINV_BASE
#define FINV_BASE 0.0f
#endif
#ifndef FINV_NM
#define FINV_NM 0
#endif
#ifndef FINV_M1
#define FINV_M1 0.0f
#endif
#ifndef FINV_M2
#define FINV_M2 0.0f
#endif
#ifndef FINV_M3
#define FINV_M3 0.0f
#endif
#ifndef FINV_M4
#define FINV_M4 0.0f
#endif
#ifndef FINV_M5
#define FINV_M5 0.0f
#endif
#ifndef FINV_M6
#define FINV_M6 0.0f
#endif
#ifndef FINV_M7
#define FINV_M7 0.0f
#endif
#ifndef FINV_M8
#define FINV_M8 0.0f
#endif
#ifndef FINV_M9
#define FINV_M9 0.0f
#endif
#ifndef FINV_M10
#define FINV_M10 0.0f
#endif

#define FISH_HALF_PI 1.57079632679489662f

/* tan(t) for t in [0, pi/2), inline (PoCL 3.0 compiles a vector tan() to an
 * out-of-line sincos call): on [0, pi/4] t P(t^2), P a degree-6 least-squares
 * fit in t^2 of tan(t)/t on Chebyshev nodes, within 1.5e-7 relative in float32
 * (measured over [0, pi/4]); above it tan t = 1 / tan(pi/2 - t), with pi/2 - t
 * formed exactly (pi/2 split in two floats; t >= pi/4 makes HI - t exact).
 * At t >= pi/2 the result is meaningless; the callers flag those points. */
INLINE cf tan_poly(const cf t)
{
    const ci big = t > 0.785398163397448310f;
    const cf x = big ? (1.57079637050628662f - t) + -4.37113900018624283e-8f : t;
    const cf z = x * x;
    cf p = 0.009449327364563942f;
    p = p * z + 0.00298545160330832f;
    p = p * z + 0.024539386853575706f;
    p = p * z + 0.053368501365184784f;
    p = p * z + 0.13339616358280182f;
    p = p * z + 0.333330899477005f;
    p = p * z + 1.0f;
    p = p * x;
    return big ? 1.0f / p : p;
}

INLINE void inverse_displacement(const cf x, const float y, cf *dx, cf *dy)
{
    const float m[10] = {FINV_M1, FINV_M2, FINV_M3, FINV_M4, FINV_M5, FINV_M6, FINV_M7, FINV_M8,
                         FINV_M9, FINV_M10};
    const cf r2 = x * x + y * y;
#if FISH_FAMILY == 0
    const cf w = SQRT_CF(r2) * FINV_W;
    const cf t = atan2_poly(w, (cf)(1.0f));   /* atan(w), w >= 0, inline (models/gain.cl) */
    const ci nz = w > 0.0f;
    cf ratio = nz ? t / (nz ? w : 1.0f) : 1.0f;
    const cf t2 = t * t;
#else
    const cf v2 = r2 * (FINV_W * FINV_W);
    cf ratio = 2.0f / (1.0f + SQRT_CF(1.0f - (4.0f * FINV_BASE) * v2));
    const cf t2 = v2;
#endif
#if FINV_NM > 0
    cf M = m[FINV_NM - 1];
    for (int i = FINV_NM - 2; i >= 0; --i)
        M = M * t2 + m[i];
    ratio = ratio + ratio * (M * t2);
#endif
    const cf q = ratio - 1.0f;
    *dx = x * q;
    *dy = y * q;
}

INLINE void forward_terms(const cf X, const cf Y, cf *exp, cf *eyp,
                          cf *ja, cf *jb, cf *jc, cf *jd)
{
    const float cc[6] = {FISH_C1, FISH_C2, FISH_C3, FISH_C4, FISH_C5, FISH_C6};
    const cf r2 = X * X + Y * Y;
    const cf u = r2 * FISH_Q;
    /* poly(u) = c1 + c2 u + ..., so the family polynomial is 1 + u poly(u), and
     * dpoly = c1 + 2 c2 u + ... is its derivative in u */
    cf poly = 0.0f, dpoly = 0.0f;
#if FISH_NC > 0
    poly = cc[FISH_NC - 1];
    dpoly = FISH_NC * cc[FISH_NC - 1];
    for (int i = FISH_NC - 2; i >= 0; --i) {
        poly = poly * u + cc[i];
        dpoly = dpoly * u + (float)(i + 1) * cc[i];
    }
#endif
    const cf Pm1 = u * poly;                    /* P - 1 (or D - 1) */
#if FISH_FAMILY == 0
    const cf P = 1.0f + Pm1;
    const cf th = SQRT_CF(u) * P;
    const cf t2 = th * th;
    const ci small = th < 0.3f;
    /* T - 1 = tan(th)/th - 1 and h = (th sec^2 th - tan th) / th^3, series below 0.3 */
    const cf ths = small ? 1.0f : th;
    const cf tn = tan_poly(ths);
    const cf Tm1_big = tn / ths - 1.0f;
    /* sec^2 = 1 + tan^2: no cos() */
    const cf h_big = (ths * (1.0f + tn * tn) - tn) / (ths * ths * ths);
    const cf Tm1_s = t2 * (1.0f / 3.0f + t2 * (2.0f / 15.0f + t2 * (17.0f / 315.0f + t2 * (62.0f / 2835.0f))));
    const cf h_s = 2.0f / 3.0f + t2 * (8.0f / 15.0f + t2 * (34.0f / 105.0f + t2 * (496.0f / 2835.0f)));
    const cf Tm1 = small ? Tm1_s : Tm1_big;
    const cf hh = small ? h_s : h_big;
    const cf T = 1.0f + Tm1;
    const cf R = Pm1 * T + Tm1;                 /* S - 1 = P T - 1 */
    /* dS/du = P' T + h P^2 (P/2 + u P'),  P' = dpoly (T'(theta) = h theta) */
    const cf dP = dpoly;
    const cf dSu = dP * T + hh * (P * P) * (0.5f * P + u * dP);
    const ci bad = (th >= FISH_HALF_PI) | (P <= 0.0f);
#else
    const cf D = 1.0f + Pm1;
    const cf iD = 1.0f / D;
    const cf R = -Pm1 * iD;                     /* 1/D - 1 */
    const cf dD = dpoly;
    const cf dSu = -dD * iD * iD;
    const ci bad = D <= 0.0f;
#endif
    const cf h = (2.0f * FISH_Q) * dSu;         /* 2 dR / d(r^2) */
#if FISH_GAIN != 0
    /* g(phi) on the radial part: (X, Y) g R, Jacobian as
     * FisheyeModel.apply_with_jacobian_parts (dg/dX, dg/dY from gain_eval) */
    cf dgx = 0.0f, dgy = 0.0f;
    const cf g = gain_eval(FISH_GAIN, FISH_GA, FISH_GB, FISH_GC, FISH_GALPHA, FISH_GCA, FISH_GSA,
                           X, Y, r2, 1, &dgx, &dgy);
    const cf gR = g * R, gh = g * h;
    cf ex = *exp + X * gR, ey = *eyp + Y * gR;
    const cf ux = R * dgx + gh * X, uy = R * dgy + gh * Y;
    cf a = 1.0f + gR + X * ux;
    cf b = X * uy;
    cf c = Y * ux;
    cf d = 1.0f + gR + Y * uy;
#else
    cf ex = *exp + X * R, ey = *eyp + Y * R;
    const cf hX = h * X;
    cf a = 1.0f + R;
    cf d = a + (h * Y) * Y;
    a = a + hX * X;
    cf b = hX * Y;
#endif
#if FISH_NT == 2
    const float p1 = FISH_P1, p2 = FISH_P2;
    const cf XY = X * Y;
    ex += p1 * (r2 + 2.0f * X * X) + (2.0f * p2) * XY;
    ey += (2.0f * p1) * XY + p2 * (r2 + 2.0f * Y * Y);
    a += (6.0f * p1) * X + (2.0f * p2) * Y;
    b += (2.0f * p1) * Y + (2.0f * p2) * X;
#if FISH_GAIN != 0
    c += (2.0f * p1) * Y + (2.0f * p2) * X;
#endif
    d += (2.0f * p1) * X + (6.0f * p2) * Y;
#endif
    const cf nan_ = (cf)(NAN);
    *exp = bad ? nan_ : ex;
    *eyp = bad ? nan_ : ey;
#if FISH_GAIN != 0
    *ja = a; *jb = b; *jc = c; *jd = d;
#else
    *ja = a; *jb = b; *jc = b; *jd = d;
#endif
}

#endif /* INVERSE_KIND == 3 */
