/* The OpenCV model (INVERSE_KIND 1): the source position of output pixel
 * (u, v) is OpenCV's own closed form (initUndistortRectifyMap(K, D, R, P)),
 * evaluated exactly: no fitted inverse, no Newton steps, no framing scale
 * (new_K, or P's left 3x3, frames the output; RECTIFY applies R).  NumPy twin: unbend/calib/opencv_model.py
 * (OpenCVModel.maps); host constants: codegen.opencv_defines.
 *
 * Model interface (README.md): defines source_offset(u, v, &bx, &by), the
 * source offsets of the CW output pixels (u, v) of one row; the source
 * positions are (u + bx, v + by).
 */
#if INVERSE_KIND == 1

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
#ifndef RECTIFY
#define RECTIFY 0            /* 1: a rectification R (stereo): x, y from OCV_H0..H8 */
#endif
#ifndef OCV_H0
#define OCV_H0 1.0f
#endif
#ifndef OCV_H1
#define OCV_H1 0.0f
#endif
#ifndef OCV_H2
#define OCV_H2 0.0f
#endif
#ifndef OCV_H3
#define OCV_H3 0.0f
#endif
#ifndef OCV_H4
#define OCV_H4 1.0f
#endif
#ifndef OCV_H5
#define OCV_H5 0.0f
#endif
#ifndef OCV_H6
#define OCV_H6 0.0f
#endif
#ifndef OCV_H7
#define OCV_H7 0.0f
#endif
#ifndef OCV_H8
#define OCV_H8 1.0f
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

/* OpenCV's closed form, in the order of initUndistortRectifyMap (R = I):
 *   x = u IFX + OX, y = v IFY + OY, r2 = x^2 + y^2
 *   kr = (1 + r2 (k1 + r2 (k2 + r2 k3))) [/ (1 + r2 (k4 + r2 (k5 + r2 k6)))]   (RATIONAL)
 *   xd = x kr + p1 2xy + p2 (r2 + 2x^2),  yd = y kr + p1 (r2 + 2y^2) + p2 2xy
 *   [xd += r2 (s1 + s2 r2), yd += r2 (s3 + s4 r2)]                              (PRISM)
 *   [(X, Y, W) = T (xd, yd, 1), xd = X / W, yd = Y / W  (W == 0: no division)]  (TILT)
 *   source = (fx xd + cx, fy yd + cy)
 * The y terms are per row (scalars). */
/* at output columns fu (CW lanes; integers, or the lattice's fractional
 * columns: lattice.cl with -DLATTICE_FULL) of row v */
#define SOURCE_OFFSET_F 1
INLINE void source_offset_f(const cf fu, const int v, cf *bx, cf *by)
{
#if RECTIFY
    /* rectified (R, P; cv2.initUndistortRectifyMap(K, D, R, P)): the ray
     * (X, Y, W) = H (u, v, 1), H = OCV_H0..H8 = inv(P[:, :3] R), divided as
     * OpenCV does (no sign test); the row terms are scalars.  NumPy twin of
     * the float32 order: opencv_model.homography_float32 */
    const float fv = (float)v;
    const cf Xr = fu * OCV_H0 + (fv * OCV_H1 + OCV_H2);
    const cf Yr = fu * OCV_H3 + (fv * OCV_H4 + OCV_H5);
    const cf Wr = fu * OCV_H6 + (fv * OCV_H7 + OCV_H8);
    const cf iwr = 1.0f / Wr;
    const cf x = Xr * iwr;
    const cf y = Yr * iwr;
    const cf y2 = y * y;
#else
    const cf x = fu * OCV_IFX + OCV_OX;
    const float y = (float)v * OCV_IFY + OCV_OY;          /* per row */
    const float y2 = y * y;
#endif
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

INLINE void source_offset(const ci u, const int v, cf *bx, cf *by)
{
    source_offset_f(CTO_F(u), v, bx, by);
}

#endif /* INVERSE_KIND == 1 */
