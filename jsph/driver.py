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

import dataclasses
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .build import Simulation
from .diagnostics import make_observe, total_energy
from .model import ERROR_NAMES, State
from .step import make_step, rollout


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
    """advance(params, state, n_end) -> (state, records): `chunk` guarded steps; records are
    sampled every `every` steps (chunk must be a multiple of every)."""
    step = make_step(sim.model)
    observe = make_observe(sim.model)

    def guarded(params, s, n_end):
        go = (s.step < n_end) & (s.error == 0)
        return jax.lax.cond(go, lambda s: step(params, s), lambda s: s, s)

    def advance(params, state, n_end):
        def outer(s, _):
            s = jax.lax.fori_loop(0, every, lambda _, s: guarded(params, s, n_end), s)
            rec = observe(params, s)
            rec["step"] = s.step
            return s, rec
        return jax.lax.scan(outer, state, None, length=chunk // every)

    return advance


def simulate(sim: Simulation, params=None, n_steps: int | None = None, checkpoint=False):
    """Pure rollout from sim.init(params): returns (final state, per-step observations)."""
    params = sim.params if params is None else params
    state = sim.init(params)
    return rollout(make_step(sim.model), params, state, n_steps or sim.n_steps,
                   observe=make_observe(sim.model), checkpoint=checkpoint)


def describe_error(sim: Simulation, state: State) -> str:
    code = int(state.error)
    names = [name for bit, name in ERROR_NAMES.items() if code & bit]
    i = int(state.err_index)
    where = ""
    if 0 <= i < sim.model.n:
        body = int(sim.model.body[i])
        pos = np.asarray(sim.model.X[i])
        where = f" at particle {i} (body {body}, reference position {np.array2string(pos, precision=3)} m)"
    step = int(state.err_step)
    t = step * float(sim.params["run.dt"])
    hint = ""
    if code & 1:
        hint = "; the run went unstable: lower run.cfl / run.dt or raise numerics.visc_alpha"
    return f"step {step} (t = {t:.4g} s): {' and '.join(names)}{where}{hint}"


def run(sim: Simulation, params=None, *, progress: bool | None = None, chunk: int | None = None,
        every: int | None = None, on_chunk: Callable | None = None, state: State | None = None,
        throw: bool = True) -> Result:
    """Run the simulation to sim.n_steps on the host.

    on_chunk(state, records) is called after every chunk (records: numpy dict of that chunk).
    `state` resumes from a given state (restart). With throw=False an error is reported in the
    summary instead of raised."""
    params = sim.params if params is None else params
    every = every or sim.scene.get("run.record_every", 1)
    chunk = chunk or sim.scene.get("run.chunk", 500)
    chunk = max(every, (chunk // every) * every)
    advance = jax.jit(make_advance(sim, chunk, every))
    t0 = time.perf_counter()
    state = sim.init(params) if state is None else state
    n_end = jnp.asarray(sim.n_steps, jnp.int32)
    compiled = advance.lower(params, state, n_end).compile()
    compile_seconds = time.perf_counter() - t0
    obs0 = jax.device_get(make_observe(sim.model)(params, state))
    obs0["step"] = np.asarray(state.step)
    records = [jax.tree_util.tree_map(lambda a: np.asarray(a)[None], obs0)]
    if progress is None:
        progress = sys.stderr.isatty()
    bar = _progress(sim, progress, int(state.step))
    interrupted = False
    t_run = time.perf_counter()
    start_step = int(state.step)
    try:
        while int(state.step) < sim.n_steps and int(state.error) == 0:
            prev = int(state.step)
            state, rec = compiled(params, state, n_end)
            rec = jax.device_get(rec)
            steps = np.asarray(rec["step"])
            keep = np.concatenate([[steps[0] > prev], steps[1:] > steps[:-1]])
            rec = jax.tree_util.tree_map(lambda a: np.asarray(a)[keep], rec)
            records.append(rec)
            if on_chunk is not None:
                on_chunk(state, rec)
            if bar is not None:
                bar.update(int(state.step) - prev)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    jax.block_until_ready(state)
    wall = time.perf_counter() - t_run
    series = {k: v for k, v in _concat(records).items()}
    summary = make_summary(sim, params, state, series, wall, compile_seconds,
                           int(state.step) - start_step)
    summary["interrupted"] = interrupted
    result = Result(sim, state, series, summary, interrupted)
    if int(state.error) != 0:
        msg = describe_error(sim, state)
        summary["error"] = msg
        if throw:
            raise SimulationError(msg, result)
    return result


def _concat(records):
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *records)


def _progress(sim, enabled, initial):
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None
    return tqdm(total=sim.n_steps, initial=initial, unit="step", dynamic_ncols=True,
                desc=sim.scene.get("scene.name", "run"),
                postfix={"particles": sim.model.n})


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
    out = {"scene": sim.scene.get("scene.name", "scene"), "particles": sim.model.n,
           "steps": int(state.step), "dt": dt, "simulated_time": float(state.t),
           "wall_seconds": wall, "compile_seconds": compile_seconds,
           "particle_steps_per_second": sim.model.n * steps_run / wall if wall > 0 else 0.0,
           "precision": str(np.dtype(sim.dtype)), "device": jax.devices()[0].device_kind,
           "dt_limit": sim.info.get("dt_limit"), "error": None,
           "energy": energy_summary(series)}
    out.update(sim.summarize(sim, params, state, series))
    return out
