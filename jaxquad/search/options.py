"""The options of a tuning run, declared once: each with its default and its help text.

:func:`jaxquad.search.tune.run_tune` takes them as keywords and the command line makes one flag of
each (``train_samples`` is ``jaxquad tune --train-samples``, its help ``metadata["help"]``, its
choices ``metadata["choices"]``), so an option is added, renamed or documented in one place. This
module imports nothing heavy: ``jaxquad tune --help`` reads it without importing JAX.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from jaxquad.choices import OBJECTIVES

#: Truncated backpropagation window, samples (2 s at dt = 0.2 s). On 16 paper-inertia plants,
#: DO-AFMPC, float32, d J / d Q over 150 samples, the median / max gradient norm is 2.6e-3 / inf with
#: the full derivative, 7.8e-4 / 4.5e7 with a 50-sample window, 7.8e-4 / 122 at 25, 3.2e-4 / 2.0e-2
#: at 10: only the shortest window keeps the largest gradient small. The loops are locally very
#: sensitive (the implicit gradient matches central differences only for steps below ~1e-8;
#: docs/model.md, "Gradient health"), so the full derivative says little about larger steps.
DEFAULT_GRADIENT_WINDOW = 10


def _option(default: Any, help: str, **metadata: Any) -> Any:
    return dataclasses.field(default=default, metadata={"help": help, **metadata})


@dataclasses.dataclass(frozen=True, kw_only=True)
class TuneOptions:
    """What a tuning run may be asked, in the command line's order; None: a default that depends on
    the study (the help says which). :func:`jaxquad.search.tune.run_tune` checks them."""

    params: tuple[str, ...] | None = _option(
        None,
        "Parameters to tune (repeat the option, or separate names by commas): MPC family q, w, "
        "observer_lambda, sigma_deg (default q and w); pid kp, ki, kd (default all three); a user "
        "controller its float fields (default all but dt).",
    )
    objective: str = _option(
        "mean",
        "Risk over the batch of the per-sample cost J = sum of squared per-axis RMSE (+ the chatter term).",
        choices=OBJECTIVES,
    )
    chatter_weight: float = _option(
        0.0,
        "Weight w of the input's chatter in J: J += w * sum of squared per-axis chatter (total variation "
        "of u per second, N m/s), w in rad^2 s^2/(N m)^2; 0 (default): tracking alone.",
    )
    controller: str | None = _option(
        None,
        "The study's controller to tune, or a user factory module:function (added to the study; "
        "docs/controllers.md). Default: do-afmpc, else the first.",
    )
    train_samples: int = _option(64, "Plants in the training batch.")
    test_samples: int = _option(256, "Plants in the held-out batch.")
    steps: int = _option(40, "Optimiser (Adam) steps.")
    learning_rate: float = _option(
        0.05, "Adam step, in log (or atanh) coordinates; a user field of mixed sign as it is."
    )
    clip: float = _option(1.0, "Global-norm gradient clipping threshold.")
    gradient_window: int | None = _option(
        DEFAULT_GRADIENT_WINDOW, "Truncated backpropagation window, samples (docs/model.md, Gradient health)."
    )
    seed: int | None = _option(None, "Training design seed. Default: the study's.")
    test_seed: int | None = _option(None, "Held-out design seed. Default: seed + 1.")
    out: Path | None = _option(None, "Output folder. Default: runs/<study>/tuning.")
    progress: bool = _option(True, "Show progress bars.")
