"""jsph: a JAX-vectorised, differentiable SPH engine for solids in fast dynamics.

Reference: P. Profizi, A. Combescure, K. Ogawa, "SPH modeling of adhesion in fast dynamics:
application to the Cold Spray process", C. R. Mécanique 344 (2016), doi:10.1016/j.crme.2016.02.001.

Library entry points (the CLI uses the same functions):

    import jsph
    flat = jsph.load_scene("cylinder", ["impact.velocity=30"])   # validated flat scene
    sim = jsph.build(flat)                                        # Model, Params, initial State
    result = jsph.run(sim)                                        # host driver: chunks + summary
    result.summary["rebound_velocity"], result.series["kinetic"], result.state.x
    run = jsph.load("run.h5")          # a run file of `jsph run --out`: nested numpy dict
"""
# Before the imports: jsph.io records it in every run file.
__version__ = "0.1.0"

from . import pointmass, testscenes  # noqa: F401 (their scene builders register on import)
from .build import Simulation, build
from .driver import Result, SimulationError, run, simulate
from .io import load
from .model import Model, State
from .scene import SceneError, builtin_names
from .scene import load as load_scene
from .step import initial_state, make_step, rollout

__all__ = ["Simulation", "build", "Result", "SimulationError", "run", "simulate", "Model", "State",
           "SceneError", "builtin_names", "load_scene", "load", "initial_state", "make_step", "rollout",
           "__version__"]
