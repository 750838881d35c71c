"""The term and material interfaces, and their registries.

A physics term that carries its own sub-state, records or outcomes is declared once, as a `Term`:
a record of pure functions (in the spirit of optax's `GradientTransformation(init, update)`), each
optional. The step (`step.make_step`, `step.initial_state`), the per-step diagnostics (`diagnostics.make_observe`),
the builder's summary (`impact.summarize_impact`), the snapshot writer (`io.particle_fields`), the
differentiable outcomes (`gradients.outcomes_from`) and the driver's error message
(`driver.describe_error`) iterate over `active(model)` instead of asking for a term by name.

    Term(name, enabled, init, initial_work, stage, observe, summarize, outcomes,
         particle_fields, describe_error, error_bits)

- enabled(model) -> bool: static (read once, when the step or the summary is assembled);
- init(model, params) -> dict: the sub-state state.terms[name] at t = 0 (traced);
- initial_work(model) -> {name: 0}: the term's entries of state.work (traced);
- stage(model, params, state, v_half, m) -> (v_half, state): a velocity correction applied after
  the first half kick and before the drift (contact and adhesion impulses, §2.3–2.5; traced);
- observe(model, params, state) -> dict of small per-step records (traced, inside the scan);
- summarize(sim, params, state, series) -> dict of JSON-able summary fields (host, numpy);
- outcomes(sim, params, state, series) -> dict of jnp scalars (differentiable,
  `jsph.runs.gradients`);
- particle_fields(model, params, state) -> {name: (n, ...) numpy}: snapshot fields (host);
- describe_error(model, state) -> str: what the term's `error_bits` need (host message).

The force of a term is not part of this record: force terms are the (name, function) table of
`step.force_terms`, where each is one line, because the step's own terms (sph, hourglass,
viscosity) live in `jsph.step` below this module.

The constitutive law is a `Material` (option 'material'), looked up once by `material_of(model)`:

    Material(name, stress_update, init, observe, summarize, outcomes, first_piola)

- stress_update(model, params, sub, F, v_half) -> (P (n, d, d), sub, {error bit: (n,) mask}),
  called by `step.sph_internal` with sub = a copy of state.terms['sph'];
- init(model, params) -> dict merged into state.terms['sph'] at t = 0;
- observe / summarize / outcomes as for a term;
- first_piola(params, F) -> P (numpy) for a law whose stress is a function of F alone (snapshot
  output); None for a rate-form law that stores its stress in the sub-state.

Adding a term or a law is its module plus one line in `TERMS` or `MATERIALS`.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from . import contact, elastic, outcome, plasticity, softstick
from ..core.errors import CAPACITY_BITS


class Term(NamedTuple):
    name: str
    enabled: Callable
    init: Callable | None = None
    initial_work: Callable | None = None
    stage: Callable | None = None
    observe: Callable | None = None
    summarize: Callable | None = None
    outcomes: Callable | None = None
    particle_fields: Callable | None = None
    describe_error: Callable | None = None
    error_bits: int = 0


class Material(NamedTuple):
    name: str
    stress_update: Callable
    init: Callable | None = None
    observe: Callable | None = None
    summarize: Callable | None = None
    outcomes: Callable | None = None
    first_piola: Callable | None = None


def _contact_particle_fields(model, params, state) -> dict:
    """'stuck' (n,) uint8: 1 on the particles in an active link. The links are kept per surface
    particle (`contact.stuck_mask`), so they are scattered onto all particles."""
    flags = np.zeros(model.n, np.uint8)
    surf = np.asarray(model.extra["contact_surf"])
    flags[surf] = np.asarray(contact.stuck_mask(model, state.terms["contact"]))
    return {"stuck": flags}


CONTACT = Term("contact", enabled=lambda model: model.has("contact"),
               init=contact.initial_substate, initial_work=contact.initial_work,
               stage=contact.contact_stage, observe=contact.observe, summarize=contact.summarize, outcomes=softstick.outcomes,
               particle_fields=_contact_particle_fields, describe_error=contact.describe_overflow,
               error_bits=CAPACITY_BITS)

# The impact outcome (bounce / stick / not_separated relative to the substrate, spin, energy
# split): records and summary fields of every impact scene (`jsph.physics.outcome`).
OUTCOME = Term("outcome", enabled=lambda model: bool(model.option("impact", False)),
               observe=outcome.observe, summarize=outcome.summarize)

# In the order their records, summary fields and outcomes are merged.
TERMS: tuple[Term, ...] = (CONTACT, OUTCOME)


ELASTIC = Material("elastic", stress_update=elastic.stress_update, first_piola=elastic.first_piola)
JOHNSON_COOK = Material("johnson_cook", stress_update=plasticity.stress_update,
                        init=plasticity.initial_substate, observe=plasticity.observe,
                        summarize=plasticity.summarize, outcomes=plasticity.outcomes)

MATERIALS: dict[str, Material] = {m.name: m for m in (ELASTIC, JOHNSON_COOK)}
DEFAULT_MATERIAL = ELASTIC.name


def material_of(model) -> Material:
    """The model's constitutive law (option 'material', elastic when the option is absent, as in
    the point-mass scenes). A ValueError names the allowed laws."""
    name = model.option("material", DEFAULT_MATERIAL)
    if name not in MATERIALS:
        raise ValueError(f"model option material = {name!r}: allowed {', '.join(MATERIALS)}")
    return MATERIALS[name]


def active(model) -> tuple[Term, ...]:
    """The registered terms this model turns on, in registry order."""
    return tuple(t for t in TERMS if t.enabled(model))


def hooks(model, field: str) -> list:
    """The non-None `field` functions of this model's active terms, then of its material (the
    order in which records, summary fields and outcomes are merged)."""
    fns = [getattr(t, field) for t in active(model) if getattr(t, field, None) is not None]
    mat = getattr(material_of(model), field, None)
    return fns + ([mat] if mat is not None else [])
