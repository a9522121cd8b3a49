"""`lustwin bench registration`: seconds per registration (base method and Algorithm 5).

One twin case (default patient, pneumoperitoneum, probe swept onto the target tumour) is
made once; the base method and the full Algorithm 5 are then timed on it, with their
true TRE, so a speed-up that costs accuracy shows. The solver's dense solves run on one
BLAS thread (`algorithms.registration.blas`), so the figures hold on a shared machine.
"""

from __future__ import annotations

import time

import numpy as np

from algorithms.registration.base import ImageAnnotations, reg_prp_to_lap
from algorithms.registration.metrics import true_tre_mm
from algorithms.registration.model import DeformableModel
from algorithms.registration.refine import ProbeModel, RefineOptions, register
from scenarios.studies.registration import (
    CASES,
    make_case,
    preop_model,
    probe_start,
    us_observation,
)


def bench_registration(quick: bool = False) -> dict:
    """Time the base method and Algorithm 5 on one twin case (`quick`: one repetition).

    Returns:
        A flat dict: seconds per model set-up, base registration and full registration
        (median of the repetitions; wall and process CPU time), and the true TRE (centroid,
        mm) of both.
    """
    reps = 1 if quick else 3
    case, *_ = make_case(CASES[0], seed=0)
    t0 = time.perf_counter()
    model = DeformableModel(preop_model(case))
    t_model = time.perf_counter() - t0
    ann = ImageAnnotations(case.silhouette, case.falciform, case.ridge)
    us = us_observation(case)
    probe = ProbeModel(case.probe_radius, case.head_length, case.transducer_length,
                       case.us_start)
    lup, xi0, theta0, _ = probe_start(case)
    t_base, t_full, c_base, c_full, base, full = [], [], [], [], None, None
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        base = reg_prp_to_lap(model, ann, case.K, case.T_cam_preop_nominal)
        t_base.append(time.perf_counter() - t)
        c_base.append(time.process_time() - c)
        t, c = time.perf_counter(), time.process_time()
        full = register(model, ann, case.K, case.T_cam_preop_nominal, lup.silhouette_points,
                        xi0, us, probe, RefineOptions(), theta0=theta0)
        t_full.append(time.perf_counter() - t)
        c_full.append(time.process_time() - c)
    return {
        "model_setup_s": round(t_model, 3),
        "base_registration_s": round(float(np.median(t_base)), 2),
        "full_registration_s": round(float(np.median(t_full)), 2),
        # CPU seconds of this process: what the wall times would be on an idle core.
        "base_registration_cpu_s": round(float(np.median(c_base)), 2),
        "full_registration_cpu_s": round(float(np.median(c_full)), 2),
        "base_tre_centroid_mm": round(true_tre_mm(model.tumour(base.pose),
                                                  case.gt_tumour_vertices)["centroid_mm"], 2),
        "full_tre_centroid_mm": round(true_tre_mm(full.tumour_cam,
                                                  case.gt_tumour_vertices)["centroid_mm"], 2),
        "full_flags": ",".join(full.flags) or "none",
        "n_controls": model.n_controls,
        "repetitions": reps,
    }
