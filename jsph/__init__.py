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

from .scenes import impact, testscenes, two_mass  # noqa: F401 (their scene builders register on import)
from .scenes.build import Simulation, build
from .runs.driver import Result, SimulationError, run, simulate
from .io import load
from .physics.model import Model, State
from .scenes.scene import SceneError, builtin_names
from .scenes.scene import load as load_scene
from .step import initial_state, make_step, rollout
# The modules the README and docs name as `from jsph import <module>` / `jsph.<module>.<name>`
# (their homes: jsph/core, jsph/physics, jsph/runs; jsph.native and jsph.io are packages).
from . import diagnostics, io, native, step  # noqa: F401,E402
from .core import errors, geometry, keys, neighbors  # noqa: F401
from .physics import contact, outcome, plasticity, sph  # noqa: F401
from .runs import calibrate, driver, gradients, sharding, sweep  # noqa: F401

__all__ = ["Simulation", "build", "Result", "SimulationError", "run", "simulate", "Model", "State",
           "SceneError", "builtin_names", "load_scene", "load", "initial_state", "make_step", "rollout",
           "__version__"]
