/* unbend undistortion program, part 1: the structural options.
 *
 * The undistortion program is several files joined by the host in one fixed
 * order (unbend/host/source.py, README.md beside this file), each preceded by
 * a #line directive so build logs name the file and line.  Every macro has a
 * default, so the joined program builds with no options at all (an identity
 * model); the host (unbend/host/codegen.py) sets them with -D options.
 *
 * Pixel convention: pixel centres at integer coordinates, (0, 0) is the
 * centre of the top-left pixel (as OpenCV).  Images are HxWxC interleaved,
 * row-major, tightly packed.
 *
 * Each work item computes PPW consecutive output pixels of one row, VW at a
 * time as one OpenCL vector (PPW = VW = 1 on GPUs; on CPUs VW = 8, PPW = 16
 * or 64).  Explicit vectors because PoCL's work-group vectoriser gives up on
 * this kernel (LLVM's SLP pass pairs the x and y arithmetic into 2-wide
 * vectors first, and the loop vectoriser then refuses the work-item loop).
 * Other PoCL facts this code follows (measured, PoCL 3.0): private arrays
 * live in per-work-item memory and vloadn/vstoren are out-of-line calls, so
 * lanes are moved with .sN components; helpers must be always_inline; work
 * items past the edge clamp instead of branching.  Hot code avoids the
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
#define REFINE 0             /* Newton steps on the forward model: 0 to 4 */
#endif
#ifndef VW
#define VW 1                 /* output pixels per sampler call (one vector), along x: 1, 4 or 8
                                (16 crashes PoCL on AVX2: the 512-bit vector ABI);
                                the image width must be at least VW */
#endif

#ifndef INVERSE_KIND
#define INVERSE_KIND 0       /* how output pixels map to source positions:
                                0: Brown closed-form inverse + REFINE Newton steps
                                   (models/brown.cl, newton.cl);
                                1: OpenCV's own closed form (initUndistortRectifyMap), exact
                                   (models/opencv.cl);
                                2: OpenCV's fisheye model (fisheye.initUndistortRectifyMap),
                                   exact (models/opencv_fisheye.cl);
                                3: the fisheye families (Kannala-Brandt, division): closed form
                                   + REFINE Newton steps (models/fisheye.cl, newton.cl) */
#endif
#ifndef INTERP
#define INTERP 0             /* the sampler (samplers/): 0 bilinear (thesis Eq 2-2),
                                1 nearest (nearest.cl), 2 bicubic (Keys a = -0.75, bicubic.cl) */
#endif
#ifndef PPW
#define PPW VW               /* output pixels per work item along x: VW, or 16 or 64 with VW 8
                                (64: the Newton lattice, lattice.cl) */
#endif
#if PPW != VW && !(VW == 8 && (PPW == 16 || PPW == 64))
#error "PPW must be VW, or 16 or 64 with VW 8"
#endif
