"""The host driver: runs a Simulation in compiled chunks of the scan, records the time series,
shows progress, checks the error bits after every chunk and builds the summary.

Two run paths share one step:
- `simulate(sim, params)`: the whole rollout as one pure function (differentiable, vmappable);
- `run(sim)`: chunks of `run.chunk` steps under one compiled `advance`, with progress, output
  hooks (HDF5), Ctrl-C handling and error reporting. A step is taken only while
  ``step < n_end and error == 0``, so the state freezes at the step that failed and one compiled
  chunk serves any number of steps.
"""
from __future__ import annotations

import contextlib
import dataclasses
import signal
import sys
import threading
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..scenes.build import Simulation
from ..diagnostics import make_observe, total_energy
from ..physics import terms
from ..core.errors import ERR_DISTORTION, ERR_ENERGY, ERROR_NAMES, ErrorBit
from ..core.keys import value
from ..physics.model import State
from ..step import make_step, rollout


class SimulationError(RuntimeError):
    """A run stopped on an error bit; `.result` holds what was computed up to the failing step."""

    def __init__(self, message, result=None):
        super().__init__(message)
        self.result = result


@dataclasses.dataclass
class Result:
    sim: Simulation
    state: State                   # final (or failing / interrupted) state
    series: dict                   # numpy time series, leading axis = recorded steps
    summary: dict
    interrupted: bool = False


def make_advance(sim: Simulation, chunk: int, every: int = 1):
    """advance(model, params, state, n_end) -> (state, records): `chunk` guarded steps; records
    are sampled every `every` steps (chunk must be a multiple of every). The model is an argument
    (not a closure) so its arrays are not baked into the compiled program as constants."""

    def advance(model, params, state, n_end):
        step = make_step(model)
        observe = make_observe(model)

        def guarded(params, s, n_end):
            go = (s.step < n_end) & (s.error == 0)
            return jax.lax.cond(go, lambda s: step(params, s), lambda s: s, s)

        def outer(s, _):
            s = jax.lax.fori_loop(0, every, lambda _, s: guarded(params, s, n_end), s)
            rec = observe(params, s)
            rec["step"] = s.step
            return s, rec
        return jax.lax.scan(outer, state, None, length=chunk // every)

    return advance


# Compiled chunks by (chunk, every, pytree structure and abstract values of the arguments). The
# chunk is a function of the Model's static fields (in its pytree structure) and of the shapes of
# its arguments only, so runs of one scene at other Params values (a Table 3 column run case by
# case) and reference updates that keep the neighbour capacity share one executable instead of
# compiling again (6-8 s on the paper's sphere). A few entries (a run's chunk, initial state and
# first observation, for four model structures): each holds an executable.
_COMPILED: dict = {}
_COMPILED_MAX = 12


def _cached(key, args, make):
    """The AOT-compiled make() for these arguments, keyed on key plus their tree structure and
    abstract values; at most _COMPILED_MAX programs are kept, least recently used dropped first."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    key = (*key, tree, tuple(jax.typeof(a) for a in leaves))
    hit = _COMPILED.pop(key, None)
    if hit is None:
        hit = jax.jit(make()).lower(*args).compile()
    _COMPILED[key] = hit                      # most recently used last
    while len(_COMPILED) > _COMPILED_MAX:
        _COMPILED.pop(next(iter(_COMPILED)))
    return hit


def compiled_advance(sim: Simulation, chunk: int, every: int, params, state, n_end):
    """The AOT-compiled `make_advance(sim, chunk, every)` for these arguments, from the cache when
    an earlier run compiled the same program."""
    return _cached(("advance", chunk, every), (sim.model, params, state, n_end),
                   lambda: make_advance(sim, chunk, every))


def compiled_init(sim: Simulation, params) -> State:
    """sim.init(params), compiled (the first force evaluation of a plastic model is slow op by
    op). With the scene's `init_model` (the model an argument) the program is compiled once for
    all runs of the same structure, as `compiled_advance` is: 2.2 s of each later run of the
    paper's sphere."""
    if sim.init_model is None:
        return jax.jit(sim.init)(params)
    return _cached(("init", sim.init_model), (sim.model, params), lambda: sim.init_model)(
        sim.model, params)


def _observe(model, params, state):
    return make_observe(model)(params, state)


def compiled_observe(sim: Simulation, params, state):
    """The per-record observation (`make_observe`) as one compiled program, cached as
    `compiled_advance` is: op by op, its ~100 small reductions would each compile on their own
    (seconds at the start of every run on a 2-core CPU)."""
    return _cached(("observe",), (sim.model, params, state), lambda: _observe)


def simulate(sim: Simulation, params=None, n_steps: int | None = None, checkpoint=False):
    """Pure rollout from sim.init(params): returns (final state, per-step observations)."""
    params = sim.params if params is None else params
    state = sim.init(params)
    return rollout(make_step(sim.model), params, state, n_steps or sim.n_steps,
                   observe=make_observe(sim.model), checkpoint=checkpoint)


def describe_error(sim: Simulation, state: State) -> str:
    code = ErrorBit(int(state.error))
    names = [name for bit, name in ERROR_NAMES.items() if code & bit]
    i = int(state.err_index)
    where = ""
    if 0 <= i < sim.model.n:
        body = int(sim.model.body[i])
        pos = np.asarray(sim.model.X[i])
        where = f" at particle {i} (body {body}, reference position {np.array2string(pos, precision=3)} m)"
        bad = _nonfinite_fields(sim.model.n, state, i)
        if bad:
            where += f"; non-finite there: {', '.join(bad)}"
    step = int(state.err_step)
    t = step * float(sim.params["run.dt"])
    hint = ""
    if code & ErrorBit.NONFINITE:
        hint = "; the run went unstable: lower run.cfl / run.dt or raise numerics.visc_alpha"
    if (code & (ErrorBit.DET_F | ErrorBit.CONTACT_SOLVE) and sim.model.option("rereference", False)
            and sim.model.option("hourglass_form", "ganzenmuller") == "ganzenmuller"):
        # The failure mode of the paper's sphere at 900-1000 m/s (docs/physics.md, "Hourglass
        # control"): reference pairs collapse at the first-contact pole under the projected
        # hourglass force; the conservative form keeps them apart and finishes those runs.
        hint += ('; at large distortion (impacts of 900 m/s and more on the paper\'s grid) '
                 'numerics.hourglass_form = "energy" keeps reference pairs apart')
    for term in terms.active(sim.model):        # capacities the overflow needs, e.g. contact's
        if term.describe_error is not None and code & term.error_bits:
            hint += "; " + term.describe_error(sim.model, state)
    return f"step {step} (t = {t:.4g} s): {' and '.join(names)}{where}{hint}"


def _nonfinite_fields(n: int, state: State, i: int) -> list:
    """Names of the per-particle fields (x, v, a, sph.sigma, sph.T ...) that are NaN/inf at
    particle i of the (frozen) failing state: the quantity that went unstable."""
    fields = {"position": state.x, "velocity": state.v, "acceleration": state.a}
    for term, sub in state.terms.items():
        if isinstance(sub, dict):
            fields.update({f"{term}.{k}": a for k, a in sub.items()
                           if np.ndim(a) >= 1 and np.shape(a)[0] == n})
    out = []
    for name, a in fields.items():
        try:
            if not np.all(np.isfinite(np.asarray(a[i]))):
                out.append(name)
        except (TypeError, ValueError):     # integer or non-numeric fields
            continue
    return out


def run(sim: Simulation, params=None, *, progress=None, chunk: int | None = None,
        every: int | None = None, on_chunk: Callable | None = None, state: State | None = None,
        throw: bool = True, handle_sigint: bool = True, on_model: Callable | None = None) -> Result:
    """Run the simulation to sim.n_steps on the host.

    progress: True (a tqdm bar with ETA and particle-steps/s), "log" (one plain line to stderr
    at most every few seconds, for batch logs), False, or None (a bar when stderr is a TTY).
    on_chunk(state, records) is called once with the starting state and its single record, then
    after every chunk (records: numpy dict of that chunk's recorded steps, key "step" included);
    `state` is the state after the last of them. `state=` resumes from a given state (restart):
    the chunks stay aligned to multiples of `chunk` counted from step 0 when the restart state
    was taken at a chunk boundary, so a resumed run repeats the uninterrupted run's arithmetic.
    on_model(sim) is called with the new Simulation whenever the host replaces the model (the
    reference-configuration update), so that a writer's restart points carry the current model.
    Ctrl-C (SIGINT, main thread, handle_sigint=True) stops after the chunk in progress and
    returns with `interrupted=True`; a second Ctrl-C aborts at once (KeyboardInterrupt). With
    throw=False an error is reported in the summary instead of raised."""
    params = sim.params if params is None else params
    every = every or value(sim.scene, "run.record_every")
    chunk = chunk or value(sim.scene, "run.chunk")
    chunk = max(every, (chunk // every) * every)
    t0 = time.perf_counter()
    state = compiled_init(sim, params) if state is None else state
    n_end = jnp.asarray(sim.n_steps, jnp.int32)
    compiled = compiled_advance(sim, chunk, every, params, state, n_end)
    observe = compiled_observe(sim, params, state)
    compile_seconds = time.perf_counter() - t0
    obs0 = jax.device_get(observe(sim.model, params, state))
    obs0["step"] = np.asarray(state.step)
    records = [jax.tree_util.tree_map(lambda a: np.asarray(a)[None], obs0)]
    if on_chunk is not None:
        on_chunk(state, records[0])
    if progress is None:
        progress = sys.stderr.isatty()
    bar = _Progress(sim, progress, int(state.step), compile_seconds)
    guard = float(value(sim.scene, "numerics.energy_guard"))
    e0 = float(np.asarray(total_energy(records[0]))[0])      # the guard's reference energy
    energy_note = ""
    interrupted = False
    separation_gap = _separation_gap(sim)
    separated_at, touched = None, False
    t_run = time.perf_counter()
    start_step = int(state.step)
    with _graceful_sigint(handle_sigint) as stop:
        try:
            while int(state.step) < sim.n_steps and int(state.error) == 0:
                if stop is not None and stop.requested:
                    interrupted = True
                    break
                prev = int(state.step)
                new_state, rec = compiled(sim.model, params, state, n_end)
                rec = jax.device_get(rec)
                steps = np.asarray(rec["step"])
                keep = np.concatenate([[steps[0] > prev], steps[1:] > steps[:-1]])
                rec = jax.tree_util.tree_map(lambda a: np.asarray(a)[keep], rec)
                # `state` advances only once the chunk is recorded everywhere, so that an abort
                # (second Ctrl-C) never leaves the returned state ahead of what on_chunk wrote.
                with _shielded(stop):       # a second Ctrl-C waits until the chunk is recorded
                    if on_chunk is not None:
                        on_chunk(new_state, rec)
                    records.append(rec)
                    state = new_state
                bar.update(int(state.step), float(state.t))
                if guard > 0 and int(state.error) in (0, ERR_DISTORTION):
                    diverged = _energy_divergence(e0, rec, guard)
                    if diverged is not None:
                        state, energy_note = _flag_energy(state, guard, *diverged)
                        break
                if separation_gap is not None:
                    if touched and int(state.error) == 0 and _separated(rec, separation_gap):
                        separated_at = float(state.t)
                        break
                    touched = touched or bool(np.any(rec["contacts"]) or np.any(rec["links"]))
                if getattr(sim, "rereference", None) is not None and int(state.error) == ERR_DISTORTION:
                    # Reference-configuration update (issue 4, plasticity.rereference_simulation):
                    # the chunk froze at the step whose distortion passed the threshold; the host
                    # makes the current configuration the reference and the run goes on. The model
                    # is an argument of the compiled chunk, so only a grown neighbour capacity
                    # recompiles.
                    old_model = sim.model
                    sim, state = sim.rereference(sim, params, state)
                    if on_model is not None:
                        on_model(sim)
                    if not _same_shapes(old_model, sim.model):
                        compiled = compiled_advance(sim, chunk, every, params, state, n_end)
            else:
                interrupted = stop is not None and stop.requested and int(state.step) < sim.n_steps
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
    jax.block_until_ready(state)
    wall = time.perf_counter() - t_run
    series = {k: v for k, v in _concat(records).items()}
    summary = make_summary(sim, params, state, series, wall, compile_seconds,
                           int(state.step) - start_step)
    summary["interrupted"] = interrupted
    if separation_gap is not None:
        summary["separated_at"] = separated_at
    result = Result(sim, state, series, summary, interrupted)
    if int(state.error) != 0:
        msg = describe_error(sim, state) + energy_note
        summary["error"] = msg
        if throw:
            raise SimulationError(msg, result)
    return result


def _separation_gap(sim: Simulation):
    """The gap [m] above which run.stop_when_separated may stop, or None where it is off or the
    scene has no contact between bodies."""
    if not value(sim.scene, "run.stop_when_separated") or not sim.model.has("contact"):
        return None
    return float(value(sim.scene, "run.separation_gap")) * sim.model.spacing


def _separated(rec: dict, gap: float) -> bool:
    """True when a chunk's records show bodies that have flown apart (the driver asks only after
    they have touched): no contact impulse and no adhesion link at any recorded step, and the
    smallest gap between listed pairs grown over the chunk and above `gap` (or no pair listed at
    all: inf). From then on no force acts between the bodies, so the impactor's momentum (the
    rebound velocity) is fixed and no link can form: stopping changes none of the outcomes. `gap`
    keeps a margin against the spring-back of the crater and the particle's own vibration (tens
    of nm at these speeds, against 0.25 of a 2.5 µm spacing by default)."""
    g = np.asarray(rec["min_gap"])
    if len(g) < 2:
        return False
    quiet = not np.any(rec["contacts"]) and not np.any(rec["links"])
    return bool(quiet and g[-1] > gap and (g[-1] > g[0] or np.isinf(g[-1])))


def _energy_divergence(e0: float, rec: dict, limit: float):
    """The first record of the chunk `rec` where energy went wrong, or None. Two tests, each
    against `limit` (numerics.energy_guard):

    - the balance: |E - E_0| / ref, with E = kinetic + stored - sum of works and ref the larger
      of |E_0| and the largest kinetic + stored energy recorded in the chunk (so a scene that
      starts at rest is not flagged for its first joule). This sees an integration error of the
      terms whose energy is stored (the stress, the plastic work, adhesion);
    - energy creation: sum of works / |E_0| (ref if E_0 = 0). The works are booked with the
      exact kick identity (jsph.step), so a term that feeds energy in keeps the balance closed
      but books positive work: the non-conservative terms of an impact (hourglass, viscosity,
      contact, absorbing boundary) can only take energy out, so net work above E_0 means a term
      created it (a spring integrated above its stability limit, a runaway hourglass term).

    Returns (step, value, which test, name and value of the largest work, E_0)."""
    tot = np.asarray(total_energy(rec))
    if tot.size == 0:
        return None
    stored = np.asarray(rec["kinetic"]).sum(-1) + np.asarray(rec["internal"]).sum(-1)
    ref = max(abs(e0), float(np.max(np.abs(stored))), 1e-300)
    err = np.abs(tot - e0) / ref
    works = {name: np.asarray(v) for name, v in rec["work"].items()}
    created = sum(works.values(), np.zeros_like(tot)) / (abs(e0) if e0 != 0 else ref)
    bad = ~(err <= limit) | ~(created <= limit)         # NaN counts as exceeded
    if not bad.any():
        return None
    k = int(np.flatnonzero(bad)[0])
    test, value = ("balance", float(err[k])) if not err[k] <= limit else ("created", float(created[k]))
    at_k = {name: float(v[k]) for name, v in works.items()}
    size = (lambda n: at_k[n]) if test == "created" else (lambda n: abs(at_k[n]))
    term = max(at_k, key=size) if at_k else None      # for creation: the largest positive work
    return int(np.asarray(rec["step"])[k]), value, test, term, at_k.get(term), e0


def _flag_energy(state: State, limit, step, value, test, term, work, e0):
    """ERR_ENERGY on the state (step of the offending record, the fastest particle), and the
    message's tail: which test failed, by how much, and the largest work term."""
    speed = np.linalg.norm(np.asarray(state.v, np.float64), axis=1)
    state = state.replace(error=jnp.asarray(int(state.error) | ERR_ENERGY, jnp.int32),
                          err_step=jnp.asarray(step, jnp.int32),
                          err_index=jnp.asarray(int(np.nanargmax(speed)), jnp.int32))
    what = ("|E - E_0| / E_ref" if test == "balance" else
            "energy created: net work of the non-conservative terms / |E_0|")
    note = (f"; {what} = {value:.3g} > numerics.energy_guard = {limit:g} (the particle named is "
            f"the fastest)")
    if term is not None:
        note += (f"; largest non-conservative work: {term} = {work:.4g} J against an initial "
                 f"energy of {e0:.4g} J")
    return state, note


class _StopRequest:
    requested = False
    shielded = False        # inside on_chunk: an abort is deferred to its end
    abort_pending = False


@contextlib.contextmanager
def _shielded(stop):
    if stop is None:
        yield
        return
    stop.shielded = True
    try:
        yield
    finally:
        stop.shielded = False
    if stop.abort_pending:
        raise KeyboardInterrupt


@contextlib.contextmanager
def _graceful_sigint(enabled: bool):
    """Turn the first SIGINT into a stop request checked between chunks (the compiled chunk is
    never cut in the middle, so the state stays consistent with what was written); a second one
    raises KeyboardInterrupt as usual. Only in the main thread (signal handlers live there)."""
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield None
        return
    stop = _StopRequest()

    def handler(signum, frame):
        if stop.requested:
            if stop.shielded:           # never cut a write of the output file in half
                stop.abort_pending = True
                return
            raise KeyboardInterrupt
        stop.requested = True
        print("\njsph: interrupt: stopping after the current chunk (Ctrl-C again to abort now)",
              file=sys.stderr, flush=True)

    try:
        old = signal.signal(signal.SIGINT, handler)
    except ValueError:          # not the main interpreter thread after all
        yield None
        return
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, old)


def _same_shapes(a, b) -> bool:
    """Same pytree structure, shapes and dtypes (a compiled chunk accepts both)."""
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    return ta == tb and all(np.shape(x) == np.shape(y) and jnp.result_type(x) == jnp.result_type(y)
                            for x, y in zip(la, lb))


def _concat(records):
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *records)


class _Progress:
    """Progress between chunks: a tqdm bar (ETA from tqdm, particle-steps/s in the postfix), a
    plain line every few seconds (mode "log"), or nothing."""

    LOG_INTERVAL = 5.0     # seconds between log lines

    def __init__(self, sim, mode, initial: int, compile_seconds: float):
        self.n, self.total, self.initial = sim.model.n, sim.n_steps, initial
        self.mode, self.bar = mode, None
        self.t0 = self.t_last = time.perf_counter()
        self.logged = False
        if mode == "log":
            print(f"jsph: {value(sim.scene, 'scene.name')}: {self.n} particles, "
                  f"{self.total} steps, compiled in {compile_seconds:.1f} s",
                  file=sys.stderr, flush=True)
        elif mode:
            try:
                from tqdm.auto import tqdm
            except ImportError:  # pragma: no cover - tqdm is a dependency
                self.mode = False
                return
            self.bar = tqdm(total=self.total, initial=initial, unit="step", dynamic_ncols=True,
                            desc=value(sim.scene, "scene.name"), file=sys.stderr)
        self.step = initial

    def update(self, step: int, t: float):
        now = time.perf_counter()
        rate = self.n * (step - self.initial) / max(now - self.t0, 1e-9)
        if self.bar is not None:
            self.bar.update(step - self.step)
            self.bar.set_postfix_str(f"{rate:.3g} particle-steps/s, t = {t:.4g} s", refresh=False)
        elif self.mode == "log" and (not self.logged or now - self.t_last >= self.LOG_INTERVAL
                                     or step >= self.total):
            left = (self.total - step) * self.n / rate if rate > 0 else float("inf")
            print(f"jsph: step {step}/{self.total} ({100.0 * step / self.total:.0f}%), "
                  f"t = {t:.4g} s, {rate:.3g} particle-steps/s, ETA {_hms(left)}",
                  file=sys.stderr, flush=True)
            self.t_last, self.logged = now, True
        self.step = step

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _hms(seconds: float) -> str:
    if not np.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"


def energy_summary(series: dict) -> dict:
    tot = np.asarray(total_energy(series))
    ke = np.asarray(series["kinetic"]).sum(-1)
    ie = np.asarray(series["internal"]).sum(-1)
    e0 = float(tot[0])
    ref = max(abs(e0), float(np.max(np.abs(ke + ie))), 1e-300)
    work = {k: float(np.asarray(v)[-1]) for k, v in series["work"].items()}
    return {"kinetic": float(ke[-1]), "internal": float(ie[-1]), "total": float(tot[-1]),
            "initial": e0, "relative_drift": float((tot[-1] - e0) / ref),
            "max_relative_drift": float(np.max(np.abs(tot - e0)) / ref), "work": work}


def make_summary(sim: Simulation, params, state: State, series: dict, wall: float,
                 compile_seconds: float, steps_run: int) -> dict:
    dt = float(params["run.dt"])
    out = {"scene": value(sim.scene, "scene.name"), "particles": sim.model.n,
           "steps": int(state.step), "dt": dt, "simulated_time": float(state.t),
           "wall_seconds": wall, "compile_seconds": compile_seconds,
           "particle_steps_per_second": sim.model.n * steps_run / wall if wall > 0 else 0.0,
           "precision": str(np.dtype(sim.dtype)), "device": jax.devices()[0].device_kind,
           "dt_limit": sim.info.get("dt_limit"), "error": None,
           "energy": energy_summary(series)}
    extra = dict(sim.summarize(sim, params, state, series))
    if isinstance(extra.get("energy"), dict):       # scene-specific energy parts join "energy"
        out["energy"].update(extra.pop("energy"))
    out.update(extra)
    return out
