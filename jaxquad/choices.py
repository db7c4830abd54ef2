"""The names a user chooses among: built-in controllers, scenarios, input limits and the paper's
open readings (docs/paper-notes.md); the first of each reading is the default.

Plain tuples that import nothing, so that the command line can offer them in its options and help
without importing JAX. The modules that implement each choice take their names from here.
"""

#: The built-in controllers (:data:`jaxquad.controllers.REGISTRY` holds one constructor each).
CONTROLLER_NAMES = ("pid", "mpc", "afmpc", "do-afmpc")
#: Section 6.1's tracking references, or Section 6.2's hover against a disturbance.
SCENARIOS = ("tracking", "hover-disturbance")
#: The input-limit readings (note 7): Section 6's numbers, or derived from the rotor speeds (X or plus frame).
LIMITS = ("paper", "motor-x", "motor-plus")
#: The airframes a study's ``[plant] preset`` names (jaxquad.params.PRESETS), and the rotor layouts.
PLANT_PRESETS = ("paper", "nano")
FRAMES = ("x", "plus")
#: The disturbance inside the plant step: a function of continuous time, evaluated at every RK4 stage,
#: or held at its value at the sample time.
DISTURBANCE_STEPS = ("continuous", "held")
#: u(-1), the input before the first sample: "zero", the first move is rate-limited from rest; "none",
#: there is no previous input, so the first move is limited in amplitude only.
PREVIOUS_INPUTS = ("zero", "none")
#: The MPC family's horizon update order, input weight and constraints (jaxquad.controllers.mpc).
HORIZON_UPDATES = ("before-solve", "after-solve")
INPUT_WEIGHTS = ("feedback", "applied")
CONSTRAINTS = ("applied", "feedback")
#: The risk measures of a batch's per-sample costs (jaxquad.objective) that gain tuning minimises.
OBJECTIVES = ("mean", "p95", "cvar")
#: The failure-probability estimators of ``jaxquad failure`` (jaxquad.analysis.rare_events).
FAILURE_METHODS = ("subset", "importance", "mc")
