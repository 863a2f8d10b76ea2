"""Synthetic set-up of the thesis' experiments (de Villiers 2007, §3.1, §3.2).

Pixel convention: pixel centres at integer coordinates, (0, 0) is the centre
of the top-left pixel (as OpenCV).

Camera (§3.1): 667 x 502 px, 78 degrees horizontal field of view, two lens
designs ("A": cameras 1-8, "B": cameras 9-32 in the thesis).

Each design is a physical projection ``r_d = f (theta + a3 theta^3 + a5 theta^5)``
(theta the field angle) with ``f`` chosen so that the horizontal half-field of
39 degrees lands on the frame edge (``r_d = 333.5 px``); the undistorted
(pinhole) image has ``r_u = f tan(theta)``.  The design's *nominal* forward
(correction, distorted -> undistorted) model is the Brown radial polynomial
``K1..K4`` fitted to that projection over the frame.  Design A's
coefficients put the correction at the top-right corner at 73 px (§3.2,
Figure 3.2); design B distorts more (it is tuned so that its a-priori RMS
straightness is about 2.4 times design A's, as Table 3.1: 4.30 / 1.77).

Each camera perturbs its design's forward model (seeded, reproducible):

* radial ``K_i * (1 + N(0, 2 %))``;
* tangential ``P1, P2 ~ N(0, 3e-7 px^-1)`` (about 0.15 px at the corner);
* distortion centre offset ``N(0, 4 px)`` per axis from the image centre;
* a conic (elliptical, Eq 6-3) angular gain with ``b ~ U(0.985, 0.997)`` and
  ``alpha ~ U(0, pi)``: a slightly tilted imager.

So no fitted model is the truth: R..R5 lack K4 and/or the centre, tangential
terms or gain.

Jig (§3.2): :func:`unbend.calib.synthetic.jig_points` (504 points on six
concentric squares, constant density per length), placed in the undistorted
plane at four positions, one per quadrant (red = top-left, green =
bottom-left, blue = top-right, black = bottom-right), pushed through the
true lens (:func:`unbend.calib.synthetic.distort_points`), plus Gaussian
centroid noise of ``NOISE_PX`` per coordinate; points outside the frame are
dropped.  About 2000 points on 96 lines per camera, as the thesis.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from unbend.calib.model import BrownModel, Gain
from unbend.calib.synthetic import distort_points, jig_points

W, H = 667, 502
SIZE = (W, H)
CX, CY = (W - 1) / 2.0, (H - 1) / 2.0
HFOV_DEG = 78.0
NOISE_PX = 0.07
#: Jig placement: half-side as a fraction of the undistorted corner's y, and
#: the centre offsets as fractions of the undistorted corner's x and y.
JIG_HALF, JIG_OX, JIG_OY = 0.82, 0.30, 0.15
POSITIONS = ("red", "green", "blue", "black")
_SIGNS = {"red": (-1, -1), "green": (-1, 1), "blue": (1, -1), "black": (1, 1)}
#: The five data combinations of §4.2.
COMBOS = (("red", "blue"), ("red", "black"), ("green", "blue"), ("green", "black"),
          ("red", "green", "blue", "black"))
COMBO_NAMES = ("red+blue", "red+black", "green+blue", "green+black", "all four")

#: Projection of each design: (a3, a5).  ``f`` follows from the 78 degree HFOV.
DESIGNS = {"A": (0.1706, 0.0), "B": (0.03, -0.05)}
N_CAMERAS_THESIS = {"A": 8, "B": 24}


def _projection_f(a3, a5):
    te = math.radians(HFOV_DEG / 2)
    return (W / 2.0) / (te + a3 * te ** 3 + a5 * te ** 5)


def nominal_forward(design: str) -> BrownModel:
    """The design's radial forward (correction) model, K1..K4, centred."""
    a3, a5 = DESIGNS[design]
    f = _projection_f(a3, a5)
    rmax = math.hypot(W / 2.0, H / 2.0) * 1.02
    th = np.linspace(0.0, 1.4, 4000)
    rd = f * (th + a3 * th ** 3 + a5 * th ** 5)
    keep = (rd <= rmax) & (np.gradient(rd) > 0)
    th, rd = th[keep], rd[keep]
    ru = f * np.tan(th)
    # r_u / r_d - 1 = K1 rd^2 + ... + K4 rd^8, solved in normalised units
    L = rmax
    x = (rd / L) ** 2
    A = np.stack([x, x ** 2, x ** 3, x ** 4], -1)[1:]
    b = ru[1:] / rd[1:] - 1.0
    k, *_ = np.linalg.lstsq(A, b, rcond=None)
    K = tuple(float(k[i]) / L ** (2 * (i + 1)) for i in range(4))
    return BrownModel((CX, CY), K)


def corner_displacement(model: BrownModel) -> float:
    """Correction at the top-right corner pixel, px."""
    ux, uy = model.apply(np.array([W - 1.0]), np.array([0.0]))
    return float(math.hypot(ux[0] - (W - 1.0), uy[0] - 0.0))


@dataclass
class Camera:
    index: int          # 1-based, as the thesis' camera numbers (A first)
    design: str
    truth: BrownModel   # forward (distorted -> undistorted)
    lines: dict         # position -> list of (n, 2) distorted, noisy lines
    undistorted: dict   # position -> list of (n, 2) exact undistorted lines

    def combo_lines(self, combo) -> list:
        out = []
        for p in combo:
            out.extend(self.lines[p])
        return out


def make_truth(design: str, rng: np.random.Generator) -> BrownModel:
    nom = nominal_forward(design)
    K = tuple(k * (1.0 + rng.normal(0.0, 0.02)) for k in nom.radial)
    P = tuple(float(v) for v in rng.normal(0.0, 3e-7, 2))
    c = (CX + rng.normal(0.0, 4.0), CY + rng.normal(0.0, 4.0))
    g = Gain("conic", {"b": float(rng.uniform(0.985, 0.997)), "alpha": float(rng.uniform(0, math.pi))})
    return BrownModel(c, K, P, g)


def jig_homographies(truth: BrownModel):
    """Jig coordinates [-1, 1]^2 -> undistorted pixels for the four positions."""
    # undistorted position of the top-right corner (relative to the image centre)
    ux, uy = truth.apply(np.array([W - 1.0]), np.array([0.0]))
    Xc, Yc = abs(ux[0] - CX), abs(uy[0] - CY)
    s = JIG_HALF * Yc
    out = {}
    for p in POSITIONS:
        sx, sy = _SIGNS[p]
        out[p] = np.array([[s, 0, CX + sx * JIG_OX * Xc], [0, s, CY + sy * JIG_OY * Yc], [0, 0, 1.0]])
    return out


def make_camera(index: int, design: str, seed: int, noise: float = NOISE_PX) -> Camera:
    rng = np.random.default_rng(seed)
    truth = make_truth(design, rng)
    jig = jig_points()
    homs = jig_homographies(truth)
    lines, und = {}, {}
    for p in POSITIONS:
        Hm = homs[p]
        lines[p], und[p] = [], []
        for ln in jig:
            xu = Hm[0, 0] * ln[:, 0] + Hm[0, 2]
            yu = Hm[1, 1] * ln[:, 1] + Hm[1, 2]
            xd, yd, _ = distort_points(truth.apply, xu, yu)
            d = np.stack([xd, yd], -1) + rng.normal(0.0, noise, (xd.size, 2))
            keep = (d[:, 0] >= -0.5) & (d[:, 0] <= W - 0.5) & (d[:, 1] >= -0.5) & (d[:, 1] <= H - 0.5)
            if keep.sum() >= 3:
                lines[p].append(d[keep])
                und[p].append(np.stack([xu, yu], -1)[keep])
    return Camera(index, design, truth, lines, und)


def make_cameras(n_a: int, n_b: int, seed: int = 2007, noise: float = NOISE_PX) -> list:
    cams = []
    for i in range(n_a):
        cams.append(make_camera(i + 1, "A", seed * 1000 + i, noise))
    for i in range(n_b):
        cams.append(make_camera(n_a + i + 1, "B", seed * 1000 + 500 + i, noise))
    return cams


def design_summary() -> dict:
    out = {}
    for d, (a3, a5) in DESIGNS.items():
        nom = nominal_forward(d)
        out[d] = {"projection": f"r_d = f (theta + {a3} theta^3 + {a5} theta^5)",
                  "f_px": _projection_f(a3, a5), "nominal_K": list(nom.radial),
                  "corner_correction_px": corner_displacement(nom)}
    return out
