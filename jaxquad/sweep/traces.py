"""Time series of a sweep's worst samples (``traces.parquet``), rerun through a padded chunk."""

from __future__ import annotations

import jax
import numpy as np
import pandas as pd

from jaxquad.dynamics import AXES
from jaxquad.study.parameters import controller_varies
from jaxquad.study.spec import Study
from jaxquad.sweep.chunk import chunk_program, padded, padded_size
from jaxquad.sweep.inputs import design_rows, loop_inputs
from jaxquad.sweep.runtime import precision


def worst_samples(results: pd.DataFrame, controller: str, count: int) -> np.ndarray:
    """The ``count`` worst samples of ``controller``: diverged first, then by the RMSE norm; sorted."""
    g = results[results["controller"] == controller]
    norm = np.sqrt(sum(g[f"rmse_{a}_rad"].to_numpy(float) ** 2 for a in AXES))
    order = np.lexsort((-np.nan_to_num(norm, nan=np.inf), ~g["diverged"].to_numpy(bool)))
    return np.sort(g["sample"].to_numpy()[order[:count]])


def traces(
    study: Study, design, results: pd.DataFrame, count: int, chunk_size: int, lanes: int
) -> pd.DataFrame:
    """Per (controller, saved sample, k): time, validity, angles, rates, references and inputs."""
    frames = []
    with precision(study.precision), jax.default_matmul_precision("highest"):  # as run_chunk
        for c in results["controller"].unique():
            picked = worst_samples(results, c, count)
            samples = picked[padded(picked, padded_size(max(chunk_size, len(picked)), 1, lanes))]
            inputs = loop_inputs(study, c, design_rows(design, samples), samples)
            shared = not controller_varies(study, c)
            _, _, traj = chunk_program(
                inputs, with_trajectory=True, devices=1, lanes=lanes, shared_controller=shared
            )
            for j, s in enumerate(picked):
                t, x, r = (np.asarray(v[j]) for v in (traj.t, traj.x, traj.reference))
                u = np.vstack([np.asarray(traj.control.u[j]), np.full((1, 3), np.nan)])
                cols = {
                    "controller": c,
                    "sample": int(s),
                    "k": np.arange(len(t)),
                    "t_s": t,
                    "valid": np.asarray(traj.valid[j]),
                }
                for i, a in enumerate(AXES):
                    cols[f"{a}_rad"] = x[:, 2 * i]
                    cols[f"{a}_rate_rad_s"] = x[:, 2 * i + 1]
                    cols[f"ref_{a}_rad"] = r[:, i]
                    cols[f"u_{a}_nm"] = u[:, i]
                frames.append(pd.DataFrame(cols))
    return pd.concat(frames, ignore_index=True)
