"""The explicit step, assembled from the terms a scene turns on, and the differentiable rollout.

Central differences (Newmark beta = 0, gamma = 1/2) in velocity-Verlet form:

    v^{n+1/2} = v^n + dt/2 a^n                       half kick
    (contact and adhesion correct v^{n+1/2} so that x^{n+1} is admissible, §2.3–2.5)
    x^{n+1}   = x^n + dt v^{n+1/2}                    drift
    a^{n+1}   = f(x^{n+1}, v^{n+1/2}) / m              forces
    v^{n+1}   = v^{n+1/2} + dt/2 a^{n+1}               half kick

`make_step(model)` returns a pure `step(params, state) -> state`. Terms that the model does not
turn on are never called, so they never enter the traced program (tests inspect the jaxpr).
Nothing raises inside the step: failures set bits of `state.error` (`errors.ErrorBit`) together
with the first failing step and particle, and the host driver turns them into messages.

Work bookkeeping (`state.work[k]`, J, work done on the system by each non-conservative term k),
chosen so that kinetic + stored energies - sum of works is constant up to the O(dt^2) error of
the scheme. The kick identity K^{n+1/2} - K^{n-1/2} = (dt f^n + J) . (v^{n-1/2} + v^{n+1/2})/2
is exact, so force f_k^n is booked with the mean of the two half-step velocities around it
(contact impulses J are booked the same way, jsph.physics.contact), and a record at step n+1, whose
kinetic energy is K(v^{n+1}), also holds the last half kick dt/4 f_k^{n+1}.(v^{n+1/2} + v^{n+1}).
In recursive form, with f_k^n kept in state.terms["booked_force"] and v^{n-1/2} = v^n - dt/2 a^n:

    W_k^{n+1} = W_k^n + dt/2 f_k^n.(v^{n+1/2} - dt/4 a^n) + dt/4 f_k^{n+1}.(v^{n+1/2} + v^{n+1})

(the first step's increment is then exactly the first half kick's). A particle held at rest
(v^{n+-1/2} = 0) books nothing. Booking f_k^{n+1}.(v^{n+1/2} + v^{n+1}) dt/2 alone, as jsph did
up to December 2026, is off by -dt^2/4 f_k.a per step, a first-order error in total: on the
paper's sphere at 100 m/s with the stiff energy-form hourglass term it booked +9.8e-10 J where
the stored hourglass energy says -3.5e-9 J, and halving dt halved the gap.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .physics import boundary, elastic, sph, terms
from .core.errors import ERR_DET_F, ERR_NONFINITE, flag_error
from .core import smallmat
from .physics.model import Model, State, masses  # noqa: F401 (step.masses: the masses the terms read)


# ---------------------------------------------------------------------------------------------
# Helpers shared by the terms
# ---------------------------------------------------------------------------------------------
def longitudinal_speed(params):
    lam, mu = elastic.lame(params["material.E"], params["material.nu"])
    return jnp.sqrt((lam + 2.0 * mu) / params["material.rho"])


def _constrain(model: Model, v):
    """Zero displacement on the built-in particles (§3.3 'built-in at its base')."""
    return jnp.where(model.fixed[:, None], 0.0, v)


# ---------------------------------------------------------------------------------------------
# Pair sums of the new configuration: computed once per step, read by the force terms
# ---------------------------------------------------------------------------------------------
def _energy_hourglass(model: Model) -> bool:
    return model.has("hourglass") and model.option("hourglass_form") == "energy"


def pair_sums(model: Model, params, state: State, v_half, m) -> dict:
    """The pair sums of x^{n+1} = state.x and v^{n+1/2} that the force terms read, each computed
    once, in a step-local dict (it is never part of the carried state):

    - 'F' (n, d, d), the deformation gradient; with the viscosity term on, computed together
      with the viscosity force 'viscosity' (n, d) in one pass over the pairs
      (`sph.deformation_gradient_and_viscosity`; the step is memory-bound);
    - with the energy-form hourglass control, its pair force 'hg_pair' (n, d), its stress
      'hg_Q' (n, d, d) and the work of that stress over the step 'hg_stress_work' (see
      `_hourglass_energy_parts`).

    Empty for models without SPH bodies (point-mass scenes)."""
    if not model.has("sph"):
        return {}
    local = {}
    if model.has("viscosity"):
        c0 = longitudinal_speed(params)
        local["F"], local["viscosity"] = sph.deformation_gradient_and_viscosity(
            model, state.x, v_half, m, params["material.rho"], c0,
            params["numerics.visc_alpha"], params["numerics.visc_beta"])
    else:
        local["F"] = sph.deformation_gradient(model, state.x)
    if _energy_hourglass(model):
        local.update(_hourglass_energy_parts(model, params, state, local["F"]))
    return local


def _hourglass_energy_parts(model: Model, params, state: State, F) -> dict:
    """The energy-form hourglass force (`sph.hourglass_energy_force`) split into its pair part
    hg_pair = -alpha E s (n, d), the force of the 'hourglass' term, and its stress part
    hg_Q = alpha E / 2 Pi / V (n, d, d), whose nodal forces f(hg_Q) `sph_internal` adds to its own.

    The work of the stress part is booked from the stress power instead of from f(hg_Q), which is
    never formed: for the TLSPH operators sum_i u_i . f_i(Q) = -sum_i V_i Q_i : G_i(u) exactly,
    G(u) the corrected gradient of the field u (checked in tests/test_sph.py), and with
    x^{n+1} = x^n + dt v^{n+1/2} and F linear in x, G(v^{n+1/2}) = (F^{n+1} - F^n) / dt. Booking
    f(Q) with the mid-step velocity, dt/2 (f(Q^n) + f(Q^{n+1})) . v^{n+1/2}, gives

        hg_stress_work = -1/2 sum_i V_i (Q_i^n + Q_i^{n+1}) : (F_i^{n+1} - F_i^n)

    per step, with Q^n and F^n from the carried state. It differs from the second-order
    recursion of the other terms (module docstring) by dt^2/8 (f^{n+1}.a^{n+1} - f^n.a^n) per
    step, which telescopes: the booked totals differ by a bounded O(dt^2) term, not a growing one.
    A reference update maps the carried hg_Q as it maps P (Q F^T / J, `plasticity.rereference`),
    so the power of the next step uses the new operators."""
    pair, Q = sph.hourglass_energy_split(model, state.x, F, params["material.E"],
                                         params["numerics.hourglass"])
    vol = model.volume.astype(F.dtype)[:, None, None]
    old = state.terms["sph"]
    work = -0.5 * jnp.sum(vol * (old["hg_Q"] + Q) * (F - old["F"]))
    return {"hg_Q": Q, "hg_pair": pair, "hg_stress_work": work}


# ---------------------------------------------------------------------------------------------
# Force terms: term(model, params, state, v_half, m, local) -> (force (n, d), state), with
# local = pair_sums(model, params, state, v_half, m) of this step
# ---------------------------------------------------------------------------------------------
def sph_internal(model: Model, params, state: State, v_half, m, local):
    """Internal forces of the SPH bodies from the constitutive law chosen by option 'material'.

    With the energy-form hourglass control its stress part rides on this term's force pass: the
    internal force is linear in the stress, so f(P) + f(Q) = f(P + Q) is one pass over the pair
    arrays instead of two (the step is memory-bound, so a pass saved is time saved). See
    `_hourglass_energy_parts` for its work."""
    F = local["F"]
    sub = dict(state.terms["sph"])
    P, sub, flags = terms.material_of(model).stress_update(model, params, sub, F, v_half)
    for bit, bad in flags.items():              # non-finite stress, distortion (re-reference)
        state = flag_error(state, bit, bad)
    if _energy_hourglass(model):
        sub["hg_Q"] = local["hg_Q"]             # Q^{n+1}, for the next step's stress power
        P = P + local["hg_Q"]
    sub["F"] = F
    state = state.replace(terms={**state.terms, "sph": sub})
    detF = smallmat.det(F)
    state = flag_error(state, ERR_DET_F, detF <= 0.0)
    return sph.internal_force(model, P), state


def hourglass(model: Model, params, state: State, v_half, m, local):
    """Hourglass control, in the form the option 'hourglass_form' names: Ganzenmüller's projected
    pair force (default) or the gradient of an hourglass energy (`sph.hourglass_energy_force`:
    its pair part is this term's force, its stress part rides on `sph_internal`'s pass, both from
    `pair_sums`). Either way its work is booked as a non-conservative term's. For the energy form the
    exact work is minus the hourglass energy stored at the time (a reference update resets delta
    to zero and so releases that part as dissipation): on the paper's sphere at 100 m/s the booked
    work is -3.529e-9 J against a stored 3.530e-9 J (tests/test_sph.py checks the O(dt^2)
    agreement)."""
    if _energy_hourglass(model):
        return local["hg_pair"], state
    return sph.hourglass_force(model, state.x, local["F"], params["material.E"],
                               params["numerics.hourglass"]), state


def viscosity(model: Model, params, state: State, v_half, m, local):
    """Monaghan artificial viscosity (`sph.viscosity_force`), computed in `pair_sums` with F."""
    return local["viscosity"], state


# No term reads another's result (what they share comes from `pair_sums`); the order is that of
# the force sum.
CONSERVATIVE = ("sph",)


def force_terms(model: Model):
    """The (name, function) pairs of the force terms this model turns on, in evaluation order."""
    table = [("sph", sph_internal), ("hourglass", hourglass), ("viscosity", viscosity),
             ("absorbing", boundary.absorbing_force), ("spring", boundary.spring_force)]
    return [(k, f) for k, f in table if model.has(k)]


def evaluate_forces(model: Model, params, state: State, v_half, m, skip=()):
    """(forces {term name: (n, d)}, state, local) of the model's force terms, but those named in
    `skip`, at positions state.x and drift velocities v_half; local is this evaluation's
    `pair_sums`."""
    with jax.named_scope("pair_sums"):
        local = pair_sums(model, params, state, v_half, m)
    forces = {}
    for name, term in force_terms(model):
        if name not in skip:
            with jax.named_scope(name):
                forces[name], state = term(model, params, state, v_half, m, local)
    return forces, state, local


# ---------------------------------------------------------------------------------------------
# The step
# ---------------------------------------------------------------------------------------------
def make_step(model: Model):
    """Build `step(params, state) -> state` for this model's terms (plain Python `if`s on static
    flags: a term that is off is absent from the trace)."""
    # velocity corrections before the drift (jsph.physics.terms: contact and adhesion impulses)
    stages = [(t.name, t.stage) for t in terms.active(model) if t.stage is not None]

    def step(params, state: State) -> State:
        dt = params["run.dt"]
        m = masses(model, params)
        with jax.named_scope("kick"):
            v_half = _constrain(model, state.v + 0.5 * dt * state.a)
        for name, stage in stages:
            with jax.named_scope(name):
                v_half, state = stage(model, params, state, v_half, m)
        with jax.named_scope("drift"):
            x = state.x + dt * v_half
            state = state.replace(x=x)
        forces, state, local = evaluate_forces(model, params, state, v_half, m)
        f_total = sum(forces.values(), jnp.zeros_like(x))
        with jax.named_scope("kick"):
            a = _constrain(model, f_total / m[:, None])
            v = _constrain(model, v_half + 0.5 * dt * a)
        with jax.named_scope("bookkeeping"):
            work, booked = dict(state.work), dict(state.terms["booked_force"])
            # f^n's full kick minus the half kick the last record already booked for it
            v_back = v_half - 0.25 * dt * state.a
            for name, f in forces.items():
                if name not in CONSERVATIVE:
                    work[name] = (work[name] + 0.5 * dt * jnp.sum(booked[name] * v_back)
                                  + 0.25 * dt * jnp.sum(f * (v_half + v)))
                    booked[name] = f
            if _energy_hourglass(model):            # its stress part (_hourglass_energy_parts)
                work["hourglass"] = work["hourglass"] + local["hg_stress_work"]
            state = state.replace(v=v, a=a, t=state.t + dt, step=state.step + 1, work=work,
                                  terms={**state.terms, "booked_force": booked})
            bad = ~(jnp.all(jnp.isfinite(x), axis=1) & jnp.all(jnp.isfinite(v), axis=1))
            state = flag_error(state, ERR_NONFINITE, bad)
        return state

    return step


def initial_state(model: Model, params, velocity) -> State:
    """State at t = 0 with undeformed bodies and the given velocity field (n, d) [m/s]. The
    initial accelerations are computed by one force evaluation at rest positions."""
    dtype = model.X.dtype
    z = jnp.zeros((), dtype)
    sub = {"sph": {"strain_energy": jnp.zeros(model.n_bodies, dtype),
                   "F": jnp.broadcast_to(jnp.eye(model.dim, dtype=dtype),
                                         (model.n, model.dim, model.dim))}}
    if _energy_hourglass(model):
        sub["sph"]["hg_Q"] = jnp.zeros((model.n, model.dim, model.dim), dtype)
    material = terms.material_of(model)
    if not model.has("sph"):
        sub = {"sph": {"strain_energy": jnp.zeros(model.n_bodies, dtype)}}
    elif material.init is not None:
        sub["sph"].update(material.init(model, params))
    for term in terms.active(model):
        if term.init is not None:
            sub[term.name] = term.init(model, params)
    work = {name: z for name, _ in force_terms(model) if name not in CONSERVATIVE}
    for term in terms.active(model):
        if term.initial_work is not None:
            work.update(term.initial_work(model))
    state = State(x=model.X, v=jnp.asarray(velocity, dtype), a=jnp.zeros_like(model.X), t=z,
                  step=jnp.zeros((), jnp.int32), error=jnp.zeros((), jnp.int32),
                  err_step=jnp.full((), -1, jnp.int32), err_index=jnp.full((), -1, jnp.int32),
                  terms=sub, work=work)
    # a^0 from the forces at the reference configuration (zero for stress-free bodies, not for
    # pre-loaded ones); the work counters are not advanced by this evaluation.
    # f_k^0 of each booked term starts the work recursion (see the module docstring).
    m = masses(model, params)
    forces, state, _ = evaluate_forces(model, params, state, state.v, m)
    f_total = sum(forces.values(), jnp.zeros_like(model.X))
    booked = {k: f for k, f in forces.items() if k not in CONSERVATIVE}
    return state.replace(a=_constrain(model, f_total / m[:, None]),
                         terms={**state.terms, "booked_force": booked})


def rollout(step, params, state: State, n_steps: int, observe=None, checkpoint: bool = False):
    """Advance `state` by `n_steps` with `lax.scan`; no I/O, differentiable. If `observe` is
    given, also return its per-step outputs stacked along a leading time axis. With
    `checkpoint=True` the body is rematerialised in reverse mode (memory O(n_steps * |state|)
    -> O(n_steps * |carry| ) without the per-step residuals)."""
    def body(s, _):
        s = step(params, s)
        return s, (observe(params, s) if observe is not None else None)
    if checkpoint:
        body = jax.checkpoint(body)
    return jax.lax.scan(body, state, None, length=n_steps)
