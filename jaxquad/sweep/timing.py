"""Compute time per control step (the paper's Table 6), measured here, never assumed: ``timing.csv``."""

from __future__ import annotations

import statistics
import time

import jax
import numpy as np
import pandas as pd

from jaxquad.study.spec import Study
from jaxquad.sweep.inputs import nominal_inputs
from jaxquad.sweep.runtime import precision
from jaxquad.sweep.single import single_loop


def time_per_step(study: Study) -> pd.DataFrame:
    """Median wall time per control step of one unbatched, jitted closed loop per controller (the
    program ``jaxquad simulate`` runs), on the nominal plant and scenario (sample 0's noise key):
    ``study.timing.repeats`` runs after a compile, whose time is reported on its own."""
    rows = []
    with precision(study.precision):
        for c in study.controller_names:
            one = jax.tree_util.tree_map(lambda v: v[0], nominal_inputs(study, c, np.zeros(1, np.int64)))
            args = (one.controller, one.scenario, one.plant)
            t0 = time.perf_counter()
            compiled = single_loop.lower(*args).compile()  # timed: a program of its own
            compile_s = time.perf_counter() - t0
            runs = []
            for _ in range(study.timing.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(compiled(*args).metrics.rmse_rad)
                runs.append(time.perf_counter() - t0)
            med = statistics.median(runs)
            rows.append(
                {
                    "controller": c,
                    "controller_type": study.controller(c).type,
                    "steps": study.scenario.steps,
                    "repeats": study.timing.repeats,
                    "compile_s": compile_s,
                    "median_run_s": med,
                    "us_per_step": med / study.scenario.steps * 1e6,
                    "precision": study.precision,
                }
            )
    return pd.DataFrame(rows)
