"""Every key a scene file may hold: type, unit (SI), allowed range, meaning, and whether it is a
differentiable parameter (a leaf of Params) or a static setting of the scene.

`jsph show --help-keys` prints this table; `scene.validate` checks a scene against it and names
the key, the value and the allowed range on any violation.

Each key's default lives here, with its schema, and nowhere else: code reads a setting with
`value(flat, key)` (the scene's value, else the default; a `SceneError` naming the key where it
has neither), never with `flat.get(key, <a default of its own>)`. A key whose default follows
from other settings (`derived`, e.g. impact.temperature = material.T0) is read with `given`
and completed by the one function that knows the rule. tests/test_keys.py checks every default
against its own key's type and range, and that no module of the package repeats a default.
"""
from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class Key:
    type: type            # float, int, bool, str, list
    unit: str
    doc: str
    lo: float | None = None      # allowed range (inclusive unless open_lo/open_hi)
    hi: float | None = None
    open_lo: bool = False
    open_hi: bool = False
    choices: tuple = ()
    param: bool = False          # a differentiable float leaf of Params
    hint: str = ""               # why the range is what it is (added to range errors)
    default: object = None       # the value where the scene does not set it (None: no default)
    derived: str = ""            # or the rule that derives the default from other settings

    def range_text(self) -> str:
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.type is bool:
            return "true or false"
        if self.lo is None and self.hi is None:
            return "any"
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        return f"{'(' if self.open_lo else '['}{lo}, {hi}{')' if self.open_hi else ']'}"

    def in_range(self, v) -> bool:
        if self.choices:
            return v in self.choices
        if self.type not in (float, int):
            return True
        if isinstance(v, float) and math.isnan(v):
            return False
        if self.lo is not None and (v < self.lo or (self.open_lo and v == self.lo)):
            return False
        if self.hi is not None and (v > self.hi or (self.open_hi and v == self.hi)):
            return False
        return True


class SceneError(ValueError):
    """A scene file or override that cannot be run; the message names the key and the range."""


POS = dict(lo=0.0, open_lo=True)        # strictly positive
NONNEG = dict(lo=0.0)

KEYS: dict[str, Key] = {
    # scene
    "scene.name": Key(str, "", "name reported in summaries", default="scene"),
    "scene.kind": Key(str, "", "which builder assembles the scene",
                      choices=("impact", "two-mass", "bar", "plate"), default="impact"),
    "scene.description": Key(str, "", "free text", default=""),
    "scene.dim": Key(int, "", "spatial dimension (2 = plane strain)", choices=(2, 3), default=3),
    # geometry (impact scenes)
    "geometry.scale": Key(float, "", "multiplies every length (and the default time step)", **POS, default=1.0),
    "geometry.impactor": Key(str, "", "impactor shape", choices=("sphere", "cylinder", "disc", "box")),
    "geometry.impactor_radius": Key(float, "m", "impactor radius (sphere, cylinder, disc)", **POS),
    "geometry.impactor_height": Key(float, "m", "impactor height (cylinder)", **POS),
    "geometry.impactor_size": Key(list, "m", "impactor box size [x, y(, z)]"),
    "geometry.impactor_inset": Key(float, "spacings", "lattice points kept inside the shape shrunk by this", lo=0.0, hi=1.0, default=0.5),
    "geometry.target": Key(str, "", "target shape", choices=("box", "cylinder")),
    "geometry.target_radius": Key(float, "m", "target radius (cylinder)", **POS),
    "geometry.target_height": Key(float, "m", "target height (cylinder)", **POS),
    "geometry.target_size": Key(list, "m", "target box size [x, y(, z)]; the last axis is the impact axis"),
    "geometry.target_inset": Key(float, "spacings", "as impactor_inset, for the target", lo=0.0, hi=1.0, default=0.5),
    "geometry.placement": Key(str, "", "impact: 'symmetric' moves the impactor sideways (less than a spacing) so that its centre of mass lies over a symmetric point of the target's top layer (a lattice site or hollow: no lateral force or torque on a symmetric body by symmetry); 'centred' keeps both bodies centred on the axis as the lattice cuts them", choices=("symmetric", "centred"), default="symmetric"),
    "geometry.gap": Key(float, "spacings", "initial surface-to-surface gap between the bodies", lo=0.0, open_lo=True, default=0.2),
    "geometry.length": Key(float, "m", "bar / plate length", **POS),
    "geometry.width": Key(float, "m", "bar / plate width (thickness direction in 2D plates)", **POS),
    "geometry.clamp": Key(float, "m", "plate: length of the clamped (zero-displacement) root, added before the free length", **NONNEG, derived="two kernel supports, 4 h"),
    # initial excitation of the bar / plate validation scenes (jsph.scenes.testscenes)
    "excitation.shape": Key(str, "", "bar: 'mode' (first free-free longitudinal mode) or 'pulse' (Gaussian "
                            "axial velocity pulse at the centre); plate: 'mode' (first cantilever bending mode)",
                            choices=("mode", "pulse"), default="mode"),
    "excitation.velocity": Key(float, "m/s", "peak velocity of the initial excitation", **POS, param=True, default=1.0),
    "excitation.width": Key(float, "m", "standard deviation of the Gaussian pulse", **POS, derived="5 % of the bar length"),
    # material
    "material.E": Key(float, "Pa", "Young's modulus", **POS, param=True),
    "material.nu": Key(float, "", "Poisson's ratio", lo=-1.0, hi=0.5, open_lo=True, open_hi=True, param=True,
                       hint="nu = 0.5 is the incompressible limit (infinite bulk modulus and wave speed), "
                            "which an explicit solid solver cannot run; nu <= -1 is not a stable material"),
    "material.rho": Key(float, "kg/m^3", "density", **POS, param=True),
    "material.plastic": Key(bool, "", "Johnson–Cook plasticity (false: Saint Venant–Kirchhoff elasticity)", default=False),
    "material.eos": Key(str, "", "pressure response of the plastic material", choices=("linear", "mie-gruneisen"), default="linear"),
    "material.A": Key(float, "Pa", "Johnson–Cook initial yield stress, Eq. (9)", **POS, param=True),
    "material.B": Key(float, "Pa", "Johnson–Cook hardening modulus", **NONNEG, param=True),
    "material.N": Key(float, "", "Johnson–Cook hardening exponent", **NONNEG, param=True),
    "material.C": Key(float, "", "Johnson–Cook strain-rate coefficient", **NONNEG, param=True),
    "material.pdot0": Key(float, "1/s", "Johnson–Cook reference plastic strain rate", **POS, param=True),
    "material.M": Key(float, "", "Johnson–Cook thermal-softening exponent", **POS, param=True),
    "material.T0": Key(float, "K", "reference (initial) temperature", **POS, param=True),
    "material.T_melt": Key(float, "K", "melting temperature", **POS, param=True),
    "material.thermal_softening": Key(bool, "", "apply the temperature factor of Eq. (9)", default=True),
    "material.cp": Key(float, "J/(kg K)", "specific heat", **POS, param=True),
    "material.taylor_quinney": Key(float, "", "fraction of plastic work turned into heat", lo=0.0, hi=1.0, param=True),
    "material.c0": Key(float, "m/s", "Mie–Grüneisen bulk sound speed (default: aluminium, Steinberg 1996)", **POS, param=True, default=5386.0),
    "material.s": Key(float, "", "Mie–Grüneisen Hugoniot slope", **NONNEG, param=True, default=1.339),
    "material.gamma0": Key(float, "", "Mie–Grüneisen Grüneisen coefficient", **NONNEG, param=True, default=1.97),
    # impact
    "impact.velocity": Key(float, "m/s", "impactor speed toward the target", lo=0.0, open_lo=True, param=True,
                           hint="the impactor must move toward the target: give its speed, > 0; the "
                                "builder places it above the target and moves it along -z, or -y in 2D"),
    "impact.temperature": Key(float, "K", "initial temperature of the impactor (Johnson–Cook scenes; default material.T0, the reference temperature of Eq. (9))", **POS, param=True, derived="material.T0"),
    # contact and adhesion
    "contact.enabled": Key(bool, "", "frictionless Lagrange-multiplier contact between bodies", default=True),
    "contact.pinball_factor": Key(float, "spacings", "pinball radius (0: automatic, covers the surface)", lo=0.0, hi=2.0, default=0.0),
    "contact.capacity": Key(int, "", "contact candidates per surface particle (0: automatic)", lo=0, default=0),
    "contact.cell_capacity": Key(int, "", "surface particles per cell of the contact grid (0: automatic)", lo=0, default=0),
    "contact.skin": Key(float, "spacings", "Verlet skin of the contact candidate list", lo=0.0, open_lo=True, default=0.5),
    "contact.rebuild_every": Key(int, "steps", "rebuild the candidate list at least this often", lo=1, default=100),
    "contact.iterations": Key(int, "", "projected Gauss–Seidel/Jacobi iterations per step", lo=1, default=100),
    "contact.tolerance": Key(float, "", "relative residual tolerance of the contact solve", **POS, default=1e-6),
    "contact.fixed_iterations": Key(bool, "", "always run contact.iterations sweeps (false: stop at the tolerance; either way the solve is differentiated through its optimality conditions, in forward and reverse mode)", default=False),
    "contact.solver": Key(str, "", "contact solve: 'accelerated' (projected Jacobi sweeps with Nesterov extrapolation and gradient restart) or 'jacobi' (plain projected Jacobi sweeps); both with mass splitting, same converged impulses", choices=("accelerated", "jacobi"), default="accelerated"),
    "contact.warm_start": Key(bool, "", "start each step's contact solve from the last step's multipliers of the same pairs (false: from zero); the converged impulses are the same, the sweeps fewer", default=True),
    "contact.active_capacity": Key(int, "", "engaged contact constraints per step (0: automatic)", lo=0, default=0),
    "adhesion.enabled": Key(bool, "", "cohesive-zone adhesion of contacting pinballs, §2.5", default=False),
    "adhesion.G_c": Key(float, "J/m^2", "adhesion energy per unit area, Eq. (12)", **NONNEG, param=True, default=0.0),
    "adhesion.sigma_c": Key(float, "Pa", "maximum cohesive stress (inf: no cap, Griffith)", **POS, param=True, default=math.inf),
    "adhesion.capacity": Key(int, "", "links per surface particle (0: automatic)", lo=0, default=0),
    "adhesion.law": Key(str, "", "cohesive law of a link: 'rigid' (the paper's link, §2.5: held shut until its work of Eq. (13) reaches G_c S; Dugdale plateau for finite sigma_c) or 'exponential' (initially rigid, exponential softening t = sigma_c exp(-delta_max/delta_c), G_c = sigma_c delta_c: the energy to break is G_c S whatever the time step)", choices=("rigid", "exponential"), default="rigid"),
    "adhesion.work": Key(str, "", "rigid law: how the work of Eq. (13) is booked: 'impulse' (the kinetic energy the link's impulse removes), 'gap' (1/2 (Lambda^n + Lambda^n+1) times the actual gap change after the multiplier acted; the energy the held link removes goes to adhesion_hidden_dissipation) or 'predicted' (1/2 (Lambda^n + Lambda^n+1) times the predicted opening dt u)", choices=("impulse", "gap", "predicted"), default="impulse"),
    "adhesion.relink": Key(bool, "", "a broken pair links again (with fresh energy G_c S) when it is back in contact", default=False),
    "adhesion.activation": Key(str, "", "bonding activation: the bond capacity (G_c S and sigma_c) of a pair scaled by a smooth step of the pair's mean equivalent plastic strain or temperature ('none': always 1)", choices=("none", "plastic_strain", "temperature"), default="none"),
    "adhesion.activation_threshold": Key(float, "-, or K", "plastic strain or temperature at which the activation step is 1/2", **NONNEG, param=True),
    "adhesion.activation_width": Key(float, "-, or K", "width of the activation step: a = 1 / (1 + exp(-(phi - threshold) / width))", **POS, param=True),
    "adhesion.relaxation": Key(float, "", "width (fraction of G_c S) of the link-integrity smoothing of soft_stuck_fraction (0: the hard count)", lo=0.0, param=True, default=0.0),
    # boundaries
    "boundary.base": Key(str, "", "bottom of the target", choices=("fixed", "free"), default="fixed"),
    "boundary.absorbing": Key(bool, "", "impedance boundary on the target's bottom and sides, Eq. (22)", default=False),
    # point-mass scene
    "two_mass.M": Key(float, "kg", "impacting mass M", **POS, param=True, default=1.0),
    "two_mass.m": Key(float, "kg", "struck mass m", **POS, param=True, default=2.0),
    "two_mass.V0": Key(float, "m/s", "velocity of M before the rigid impact (negative: toward m)", param=True, default=-1.0),
    "spring.k": Key(float, "N/m", "stiffness of the spring holding m", **NONNEG, param=True, default=0.0),
    # discretisation and numerics
    "discretization.spacing": Key(float, "m", "lattice nearest-neighbour spacing", **POS),
    "discretization.lattice": Key(str, "", "particle lattice", choices=("sc", "hcp"), default="hcp"),
    "discretization.h_factor": Key(float, "spacings", "smoothing length h; the support is 2h", lo=0.6, hi=3.0, default=1.2),
    "discretization.neighbor_capacity": Key(int, "", "SPH neighbour slots per particle (0: automatic)", lo=0, default=0),
    "numerics.hourglass": Key(float, "", "hourglass coefficient alpha, either form of numerics.hourglass_form (0: off)", **NONNEG, param=True, default=0.0),
    "numerics.hourglass_form": Key(str, "", "hourglass force: 'ganzenmuller' (projected pair force, Ganzenmüller 2015) or 'energy' (minus the gradient of an hourglass energy: conservative)", choices=("ganzenmuller", "energy"), default="ganzenmuller"),
    "numerics.visc_alpha": Key(float, "", "artificial viscosity, linear coefficient (0 with beta 0: off)", **NONNEG, param=True, default=0.0),
    "numerics.visc_beta": Key(float, "", "artificial viscosity, quadratic coefficient", **NONNEG, param=True, default=0.0),
    "numerics.precision": Key(str, "", "floating point precision", choices=("float32", "float64"), default="float32"),
    "numerics.kernels": Key(str, "", "SPH pair loops, contact sweeps and material update: 'native' C++ loops (built when jsph is installed, CPU only), 'jax', or 'auto' (native where the library is there, else jax with a warning)", choices=("auto", "native", "jax"), default="auto"),
    "numerics.rereference": Key(bool, "", "Johnson–Cook: update the reference configuration when the distortion passes numerics.rereference_strain", default=True),
    # default 100 %: accurate impacts close to ~1 %; a blown-up hourglass or contact term gives
    # 100 % and more (seen at 900-1000 m/s at the paper's resolution)
    "numerics.energy_guard": Key(float, "", "stop the run when the energy balance error (initial energy minus the sum of all parts, relative to the larger of the initial and the largest kinetic + stored energy) exceeds this at a record; 0: off", **NONNEG, default=1.0),
    "numerics.rereference_strain": Key(float, "", "Green-strain norm |E|_F relative to the current reference that triggers a reference update", **POS, param=True, default=0.5),
    # run control
    "run.t_end": Key(float, "s", "simulated time", **POS),
    "run.dt": Key(float, "s", "time step (0: cfl * spacing / c_L)", **NONNEG, param=True, default=0.0),
    "run.cfl": Key(float, "", "safety factor on spacing / c_L when run.dt = 0", lo=0.0, hi=1.0, open_lo=True, default=0.2),
    "run.force_dt": Key(bool, "", "accept a run.dt above the stability limit", default=False),
    "run.chunk": Key(int, "steps", "steps per compiled chunk of the host driver", lo=1, default=500),
    "run.record_every": Key(int, "steps", "time-series sampling interval", lo=1, default=1),
    "run.stop_when_separated": Key(bool, "", "contact scenes: stop before run.t_end once the bodies have flown apart (no contact impulse and no adhesion link in a whole chunk, the smallest gap grown over it and above run.separation_gap): the impactor is then a free body whose rebound velocity and stuck fraction cannot change", default=False),
    "run.separation_gap": Key(float, "spacings", "smallest gap between the bodies (over the spacing) above which run.stop_when_separated may stop", **NONNEG, default=0.25),
}


def value(flat: dict, key: str):
    """The scene's value of `key`, else the key's default. SceneError naming the key where the
    scene does not set one that has no default (an unknown key is a programming error:
    KeyError)."""
    if key in flat:
        return flat[key]
    spec = KEYS[key]
    if spec.default is None:
        how = f" (its default is {spec.derived}: read it with keys.given)" if spec.derived else ""
        raise SceneError(f"{key} is required here and has no default{how}: set it in the scene "
                         f"({spec.doc}; allowed {spec.range_text()}{' ' + spec.unit if spec.unit else ''})")
    return spec.default


def given(flat: dict, key: str):
    """The scene's value of a key with a derived default, or None where the scene leaves it to
    the rule (`Key.derived`)."""
    assert KEYS[key].derived, f"{key} has a plain default: use value()"
    return flat.get(key)


def param(params: dict, key: str):
    """A differentiable parameter's value: its leaf of Params (present where the scene sets the
    key), else the key's default as a Python constant of the trace."""
    return params[key] if key in params else KEYS[key].default


def default_text(spec: Key) -> str:
    if spec.derived:
        return spec.derived
    if spec.default is None:
        return "required"
    if isinstance(spec.default, bool):
        return "true" if spec.default else "false"
    return repr(spec.default) if isinstance(spec.default, str) else f"{spec.default:g}"


def suggest(name: str) -> str:
    import difflib
    close = difflib.get_close_matches(name, KEYS.keys(), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def help_text() -> str:
    lines = ["key | type | unit | allowed | default | differentiable | meaning",
             "---|---|---|---|---|---|---"]
    for k, v in KEYS.items():
        lines.append(f"{k} | {v.type.__name__} | {v.unit or '-'} | {v.range_text()} | "
                     f"{default_text(v)} | {'yes' if v.param else 'no'} | {v.doc}")
    return "\n".join(lines)
