"""jaxquad's errors: one root, and a key on each that names what is at fault.

::

    JaxquadError                  anything jaxquad refuses or cannot finish
    ├── StudyError (ValueError)   a study file's key at fault (``uncertain.inertia_x.low``)
    │   └── OptionError           a keyword argument (an option) at fault (``samples``)
    │       └── RunFolderError    a run folder that cannot be used: ``key`` is the keyword naming it
    ├── ClusterError (RuntimeError)  chunks that failed on a cluster
    └── TuningError (RuntimeError)   a gain tuning that cannot take a step from the study's gains

Every message starts with the key at fault; the command line shows an option's key as its flag
(``--samples``) and exits with code 2 for every error but a cluster's or a tuning's (code 1: the input
was fine, the run could not finish).
"""

from __future__ import annotations


class JaxquadError(Exception):
    """The root of jaxquad's errors.

    Attributes:
        key: what is at fault (a study key, a keyword, a setting), or "".
        message: what is wrong and what is allowed, without the key.
    """

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}" if key else message)
        self.key = key
        self.message = message


class StudyError(JaxquadError, ValueError):
    """A study file, option or run folder that cannot be used; ``key`` is the study file's key at fault
    (an :class:`OptionError`'s is a keyword)."""


class OptionError(StudyError):
    """A keyword argument (an option) that cannot be used; ``key`` is the keyword."""


class RunFolderError(OptionError):
    """A run folder that cannot be resumed, read or reported on, or would be overwritten; ``key`` is the
    keyword that named the folder (``out``, ``run_dir``) or the setting in conflict, and the message
    names the file at fault."""


class ClusterError(JaxquadError, RuntimeError):
    """Chunks that failed on the cluster (the others are stored; resuming reruns the rest); ``key`` is
    ``scheduler``."""


class TuningError(JaxquadError, RuntimeError):
    """A gain tuning that cannot take a single step from the study's gains (a non-finite objective or
    gradient there, or every training loop diverged): valid options, a run that cannot finish;
    ``key`` is the tuned controller's study table (``controllers.NAME``), whose gains are at fault
    on the study's plants, and the message says what was non-finite and what to try."""


class StudyWarning(UserWarning):
    """A study that runs, but whose results a user should doubt before reading them (the message says
    why: a plant far from a controller's model, a controller whose every loop failed)."""
