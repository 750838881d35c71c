"""Contact and adhesion between bodies: pinballs, a Verlet candidate list, Lagrange-multiplier
impulses and cohesive links (Profizi, Combescure & Ogawa 2016, §2.3–2.5, Eqs. (10)–(13);
pinballs after Belytschko & Neal 1991, doi:10.1002/nme.1620310305).

The package, one job per module (each module's docstring gives its equations):
- `pinballs`: host side, pinball radii (§2.4), capacities, static contact/adhesion options;
- `candidates`: the Verlet candidate list of surface pairs (§2.4);
- `solve`: warm start and projected Jacobi solve of the impulses (§2.3, Eq. (10)) and its
  implicit derivative;
- `links`: cohesive links, adhesion surface (Eq. (11)), capacity G_c S (Eq. (12)), activation;
- `stage`: the contact stage of the step (geometry, solve, link work Eq. (13), breaking);
- `observe`: per-step observations, the summary and the overflow messages.
The names below are the term's face (`contact.contact_stage`, `contact.static_options`, ...).
"""
from .candidates import GRID, build_candidates
from .links import activation, adhesion_surface, link_capacity
from .observe import (STICK_FRACTION, describe_overflow, observe, rows_to_surface, sticks,
                      stuck_mask, summarize)
from .pinballs import (ADHESION_CHOICES, X_BREAK, adhesion_options, pair_rows, pinball_radii,
                       static_arrays, static_options, touching_distance)
from .solve import mass_split, warm_start, warm_start_possible
from .stage import ENGAGE, SOLVE_FAIL, contact_stage, initial_substate, initial_work

__all__ = ["GRID", "build_candidates", "activation", "adhesion_surface", "link_capacity",
           "STICK_FRACTION", "describe_overflow", "observe", "rows_to_surface", "sticks",
           "stuck_mask", "summarize", "ADHESION_CHOICES", "X_BREAK", "adhesion_options",
           "pair_rows", "pinball_radii", "static_arrays", "static_options", "touching_distance",
           "mass_split", "warm_start", "warm_start_possible", "ENGAGE", "SOLVE_FAIL",
           "contact_stage", "initial_substate", "initial_work"]
