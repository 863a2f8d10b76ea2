/* OpenCV's fisheye model (INVERSE_KIND 2, forward.kind "opencv-fisheye"): the
 * source position of output pixel (u, v) is cv2.fisheye.initUndistortRectifyMap's
 * closed form, rectification (R, P) included, evaluated exactly: no fitted
 * inverse, no Newton steps.  NumPy twin: unbend/calib/opencv_fisheye.py
 * (OpenCVFisheyeModel.maps, .distort_float32); host constants:
 * codegen.opencv_fisheye_defines.
 *
 * Model interface (README.md): a direct model, defines source_offset.
 */
#if INVERSE_KIND == 2

/* OpenCV's fisheye model (INVERSE_KIND 2), as cv2.fisheye.initUndistortRectifyMap
 * evaluates it, rectification included; host-computed float64 constants rounded
 * to float32 (unbend/host/codegen.py opencv_fisheye_defines):
 *   (X, Y, W) = H (u, v, 1),  H = FE_H0..FE_H8 = inv(new_K R) (row terms per row)
 *   W <= 0 (the ray points behind the camera): OpenCV's +-inf, here +-FE_BIG
 *          (x: -BIG if X > 0 else +BIG; y likewise), which the sampler treats
 *          as any far-away position (the border)
 *   x = X / W, y = Y / W, r = sqrt(x^2 + y^2), t = atan(r)
 *   td = t (1 + t^2 (k1 + t^2 (k2 + t^2 (k3 + t^2 k4))))
 *   s = r > 0 ? td / r : 1,   source = (fx x s + cx, fy y s + cy)   (fx .. cy of K)
 * evaluated as t = atan(rho / W), x s = X td / rho with rho = |(X, Y)| (the same
 * values, two divisions fewer). */
#ifndef FE_H0
#define FE_H0 1.0f
#endif
#ifndef FE_H1
#define FE_H1 0.0f
#endif
#ifndef FE_H2
#define FE_H2 0.0f
#endif
#ifndef FE_H3
#define FE_H3 0.0f
#endif
#ifndef FE_H4
#define FE_H4 1.0f
#endif
#ifndef FE_H5
#define FE_H5 0.0f
#endif
#ifndef FE_H6
#define FE_H6 0.0f
#endif
#ifndef FE_H7
#define FE_H7 0.0f
#endif
#ifndef FE_H8
#define FE_H8 1.0f
#endif
#ifndef FE_K1
#define FE_K1 0.0f
#endif
#ifndef FE_K2
#define FE_K2 0.0f
#endif
#ifndef FE_K3
#define FE_K3 0.0f
#endif
#ifndef FE_K4
#define FE_K4 0.0f
#endif
#ifndef FE_FX
#define FE_FX 1.0f
#endif
#ifndef FE_FY
#define FE_FY 1.0f
#endif
#ifndef FE_CX
#define FE_CX 0.0f
#endif
#ifndef FE_CY
#define FE_CY 0.0f
#endif
#define FE_BIG 1.0e30f

/* theta = atan(rho / W) for rho >= 0, W > 0, without the libm call (a scalar
 * call per lane on PoCL: it took half the kernel's time): Cephes' atanf, range
 * reduced at tan(3 pi / 8) and tan(pi / 8) and a degree-4 polynomial in z = a^2
 * (peak relative error about 2e-7, a couple of float32 ulps), with the ratio
 * rho / W folded into its one division.  rho = +inf (W -> 0+) gives pi / 2. */
INLINE cf fe_atan_ratio(const cf rho, const cf w)
{
    const ci big = rho > 2.414213562373095f * w;        /* beyond tan(3 pi / 8) */
    const ci mid = rho > 0.41421356237309503f * w;      /* beyond tan(pi / 8) */
    const cf num = big ? -w : (mid ? rho - w : rho);
    const cf den = big ? rho : (mid ? rho + w : w);
    const cf a = num / den;
    const cf y0 = big ? (cf)(1.5707963267948966f) : (mid ? (cf)(0.7853981633974483f) : (cf)(0.0f));
    const cf z = a * a;
    return y0 + ((((8.05374449538e-2f * z - 1.38776856032e-1f) * z + 1.99777106478e-1f) * z
                  - 3.33329491539e-1f) * z * a + a);
}

/* at output columns fu (CW lanes; integers, or the lattice's fractional
 * columns: lattice.cl with -DLATTICE_FULL) of row v */
#define SOURCE_OFFSET_F 1
INLINE void source_offset_f(const cf fu, const int v, cf *bx, cf *by)
{
    const float fv = (float)v;
    const cf X = fu * FE_H0 + (fv * FE_H1 + FE_H2);
    const cf Y = fu * FE_H3 + (fv * FE_H4 + FE_H5);
    const cf Wr = fu * FE_H6 + (fv * FE_H7 + FE_H8);
    /* with rho = |(X, Y)|: r = rho / W, and x s = (X / W) (td / r) = X td / rho */
    const cf rho = SQRT_CF(X * X + Y * Y);
    const cf t = fe_atan_ratio(rho, Wr);
    const cf t2 = t * t;
    const cf td = t * (1.0f + t2 * (FE_K1 + t2 * (FE_K2 + t2 * (FE_K3 + t2 * FE_K4))));
    /* r == 0: s = 1, x s = X / W */
    const cf q = rho > 0.0f ? td / rho : 1.0f / Wr;
    const cf su = FE_FX * (X * q) + FE_CX;
    const cf sv = FE_FY * (Y * q) + FE_CY;
    const cf far_x = X > 0.0f ? (cf)(-FE_BIG) : (cf)(FE_BIG);
    const cf far_y = Y > 0.0f ? (cf)(-FE_BIG) : (cf)(FE_BIG);
    *bx = (Wr > 0.0f ? su : far_x) - fu;
    *by = (Wr > 0.0f ? sv : far_y) - fv;
}

INLINE void source_offset(const ci u, const int v, cf *bx, cf *by)
{
    source_offset_f(CTO_F(u), v, bx, by);
}

#endif /* INVERSE_KIND == 2 */
