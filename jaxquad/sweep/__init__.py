"""Running a study: the samples through every controller, vmapped and chunked, stored in a run folder.

Modules, lowest first: ``backend_options`` (XLA's per-program backend options), ``runtime``
(precision, devices, XLA's options, compilation cache), ``progress``,
``inputs`` (the batch of closed loops from the study and its design), ``chunk`` (one compiled
chunk program), ``storage`` (the self-verifying run folder), ``cluster`` and ``executors`` (where
chunks run), ``timing`` and ``traces``, ``run_folder`` (a finished run folder read back and
verified: :func:`load_run`), ``engine`` (:func:`run_sweep`, :func:`resume_sweep`), ``reading_runs``
(the paper's readings run again), ``single`` (one closed loop for ``jaxquad simulate``).
"""

from jaxquad.errors import ClusterError, RunFolderError
from jaxquad.sweep.chunk import LANES, ChunkTask, run_chunk
from jaxquad.sweep.engine import resume_sweep, run_sweep
from jaxquad.sweep.inputs import loop_inputs, nominal_inputs
from jaxquad.sweep.run_folder import Readings, Run, load_run
from jaxquad.sweep.runtime import (
    precision,
    use_compilation_cache,
    use_cpu_devices,
    use_sequential_schedule,
    use_single_loop_compiler,
)
from jaxquad.sweep.storage import RunFolderWarning

__all__ = [
    "LANES",
    "ChunkTask",
    "ClusterError",
    "Readings",
    "Run",
    "RunFolderError",
    "RunFolderWarning",
    "load_run",
    "loop_inputs",
    "nominal_inputs",
    "precision",
    "resume_sweep",
    "run_chunk",
    "run_sweep",
    "use_compilation_cache",
    "use_cpu_devices",
    "use_sequential_schedule",
    "use_single_loop_compiler",
]
