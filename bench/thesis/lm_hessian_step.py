"""Side check of Hypothesis 1: the thesis LM with the 1e-8 step for its Hessian too.

LM (scalar mode, Eq 2-5) on all four positions of cameras 1 (A) and 2 (B), max 60 iterations,
Hessian central-difference step 1e-4 (unbend default) vs 1e-8 (the thesis gradient step).
Writes bench/results/thesis_lm_hessian_step.json.  Run: PYTHONPATH=. python bench/thesis/lm_hessian_step.py
"""
import sys, json, time
sys.path.insert(0, __import__('os').path.dirname(__import__('os').path.abspath(__file__)))
import reproduce, synth
from fastobj import FastObjective
from unbend.calib.optim import minimize, Criteria
reproduce._init({"cameras": [1, 2], "seed": 2007, "noise": synth.NOISE_PX})
out = []
for cam_i in (1, 2):
    lines = reproduce.camera(cam_i).combo_lines(synth.COMBOS[4])
    for model in ("R", "R2DC", "R3P2"):
        par = reproduce.make_par(model)
        obj = FastObjective(lines, par, "rms")
        for hd in (1e-4, 1e-8):
            t = time.perf_counter()
            r = minimize(obj, par.x0(), method="levenberg-marquardt", scale=par.scale,
                         criteria=Criteria.thesis_4_2(max_iter=60), hess_delta=hd)
            out.append({"camera": cam_i, "model": model, "hess_delta": hd, "fun": obj(r.x), "iterations": r.iterations,
                        "message": r.message, "wall_s": time.perf_counter() - t})
            print(out[-1], flush=True)
json.dump(out, open('bench/results/thesis_lm_hessian_step.json', 'w'))
