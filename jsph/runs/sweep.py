"""Parameter sweeps as one compiled, vmapped program (optionally sharded over devices).

`sweep(flat, vary)` runs the Cartesian product of the varied keys (each a differentiable Params
leaf: impact.velocity, adhesion.G_c, adhesion.sigma_c, material constants ...). All members share
one Model (same particles, same capacities), so the batch is a `jax.vmap` of the host driver's
compiled chunk over (params, state, n_end):

- the time step of each member is the one a single run of that member would use (run.dt = 0:
  run.cfl * spacing / (c_L + v)), and each member stops at its own step count: the guarded step of
  `driver.make_advance` makes members that are done (or failed) idle while the others finish;
- capacities (contact candidates, links) are sized once, by the builder, from the geometry alone
  (no capacity depends on a Params value such as the impact velocity): fixed-capacity lists
  cannot be reallocated under vmap (jax-md issues 101/192). A member that overflows reports it
  in its own summary (`error`), the others go on;
- reference-configuration updates (Johnson–Cook with numerics.rereference,
  `jsph.physics.plasticity`): each member then carries its own Model (a batch axis on every model
  array). A member whose distortion passes the threshold freezes (as in the host driver), the host
  re-references that member alone after the chunk, and the batch goes on; when a member's rebuilt
  neighbour lists need more slots, every member gets that capacity (`model.with_capacity`, empty
  slots add nothing) and the chunk is compiled again;
- `batch` members run at a time (memory), `devices` shards each batch's member axis over a 1-D
  `jax.sharding.Mesh` (padding the batch to a multiple of the device count by repeating its last
  member, whose copy is dropped from the results); see `jsph.runs.sharding`.

Across processes and hosts: start the same command in every process after
`jax.distributed.initialize()` (`jsph sweep ... --coordinator HOST:PORT --num-processes N
--process-id I`, or `jsph.runs.sharding.initialize`). The mesh spans the devices of all processes;
each process computes the members on its own devices (its part), the per-chunk records and
final states are gathered with `multihost_utils.process_allgather`, so `sweep` returns the same
complete `SweepResult` in every process, and the CLI writes `--summary` (and prints the JSON)
in process 0 only.

Results equal one-at-a-time `driver.run` calls within floating-point tolerance (tests).
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import sharding
from ..scenes.build import build, step_count
from ..diagnostics import make_observe
from .driver import describe_error, make_advance, make_summary
from ..core.keys import KEYS, value
from ..physics.model import ERR_DISTORTION, with_capacity
from ..scenes.scene import SceneError, validate


@dataclasses.dataclass
class SweepResult:
    runs: list            # one dict per member: varied keys by dotted name + the run summary
    wall_seconds: float
    compile_seconds: float
    batch: int
    devices: int
    run_seconds: float = 0.0   # time in the stepping loops alone (no build, no compilation)

    def to_json(self) -> dict:
        return {"wall_seconds": self.wall_seconds, "compile_seconds": self.compile_seconds,
                "run_seconds": self.run_seconds, "batch": self.batch, "devices": self.devices,
                "runs": self.runs}


def parse_vary(text: str):
    """'key=start:stop:step' (inclusive) or 'key=a,b,c' -> (key, [floats])."""
    if "=" not in text:
        raise SceneError(f"--vary expects KEY=START:STOP:STEP or KEY=A,B,C, got {text!r}")
    key, spec = (s.strip() for s in text.split("=", 1))
    try:
        if ":" in spec:
            a, b, c = (float(x) for x in spec.split(":"))
            if c <= 0 or b < a:
                raise ValueError
            n = int(math.floor((b - a) / c + 1e-9)) + 1
            values = [a + k * c for k in range(n)]
        else:
            values = [float(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise SceneError(f"--vary {text!r}: expected START:STOP:STEP with STEP > 0 and STOP >= START, "
                         f"or a comma-separated list of numbers") from None
    if not values:
        raise SceneError(f"--vary {text!r}: no values")
    return key, values


def members(vary: dict) -> list[dict]:
    keys = list(vary)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(vary[k] for k in keys))]


def _check_varied(flat, vary):
    for key, values in vary.items():
        spec = KEYS.get(key)
        if spec is None or not spec.param:
            raise SceneError(f"--vary {key}: only differentiable parameters can be swept in one "
                             f"compiled program ({', '.join(k for k, s in KEYS.items() if s.param)}); "
                             f"run separate sweeps for static keys")
        for v in values:
            validate({**flat, key: v})   # range check per value


def member_params(sim, flat, member: dict):
    """Params and step count of one member: the varied leaves set, and run.dt re-derived by the
    builder's own rule (`sim.time_step`, e.g. `impact.impact_dt`), as a single run of the member
    would choose it (an explicit run.dt, varied or not, is kept after its stability check)."""
    mflat = validate({**flat, **member})
    p = dict(sim.params)
    for k, v in member.items():
        p[k] = jnp.asarray(v, sim.dtype)
    dt = (sim.time_step(mflat) if sim.time_step is not None
          else float(mflat.get("run.dt") or sim.params["run.dt"]))
    p["run.dt"] = jnp.asarray(dt, sim.dtype)
    n_steps = step_count(mflat["run.t_end"], dt) if "run.t_end" in mflat else sim.n_steps
    return p, n_steps


def stack(trees: list):
    """Stack a list of equal pytrees along a new leading (batch) axis. Concrete leaves are stacked
    on the host (op by op, every leaf shape would compile its own stacking program); traced ones
    (a loss under `jax.grad`) with jnp."""
    def one(*a):
        if any(isinstance(u, jax.core.Tracer) for u in a):
            return jnp.stack(a)
        return jnp.asarray(np.stack([np.asarray(u) for u in a]))
    return jax.tree_util.tree_map(one, *trees)


def _rereference_members(sims: list, P_host, S, which) -> tuple[list, object]:
    """Reference-configuration update of the members `which` (frozen at ERR_DISTORTION) of a
    batch: each through its own Simulation's hook (`plasticity.rereference_simulation`, on the
    host), then every member's model padded to the largest neighbour capacity. Returns the new
    Simulations and the restacked (host) state."""
    sims = list(sims)
    states = [jax.tree_util.tree_map(lambda a, j=j: a[j], S) for j in range(len(sims))]
    for j in which:
        p_j = jax.tree_util.tree_map(lambda a, j=j: a[j], P_host)
        sims[j], states[j] = sims[j].rereference(sims[j], p_j, states[j])
    K = max(s_.model.capacity for s_ in sims)
    sims = [s_ if s_.model.capacity == K else dataclasses.replace(s_, model=with_capacity(s_.model, K))
            for s_ in sims]
    return sims, stack(states)


def sweep(flat: dict, vary: dict, *, batch: int | None = None, devices: int | None = None,
          progress: bool = False, chunk: int | None = None) -> SweepResult:
    """Run every member of the Cartesian product `vary` {key: [values]} of the scene `flat`.

    `devices`: shard each batch over that many devices (default: all visible, across processes
    after `jax.distributed.initialize()`); `batch`: members per compiled batch (rounded up to a
    multiple of the device count). Every process returns the complete result."""
    _check_varied(flat, vary)
    # One static model for all members (capacities follow from the geometry, not from the varied
    # Params), built from the largest impact velocity's scene; each member's dt and step count
    # come from member_params.
    worst = dict(flat)
    for k, vals in vary.items():
        worst[k] = max(vals) if k == "impact.velocity" else worst.get(k, vals[0])
    sim = build(validate(worst))
    mem = members(vary)
    pars, nsteps = zip(*(member_params(sim, flat, m) for m in mem))
    ndev = sharding.device_count(devices)
    batch = sharding.padded_batch(len(mem), ndev, batch)
    # Under vmap the guarded step's cond is a select: a member past its n_end still pays for its
    # steps. So the chunk divides the longest member's step count into equal pieces (no
    # overshoot past it), with at most run.chunk steps each.
    chunk = chunk or value(sim.scene, "run.chunk")
    n_max = max(nsteps)
    chunk = int(math.ceil(n_max / math.ceil(n_max / chunk)))
    mesh = sharding.batch_mesh(ndev)
    adv = make_advance(sim, chunk)
    # With reference updates every member has its own model (batched, sharded); else one model.
    per_member = getattr(sim, "rereference", None) is not None
    vadv = jax.jit(sharding.over_batch(jax.vmap(adv, in_axes=(0 if per_member else None, 0, 0, 0)),
                                       mesh, (per_member, True, True, True)))
    vinit = jax.jit(sharding.over_batch(jax.vmap(sim.init), mesh, (True,)))
    observe = make_observe(sim.model)
    vobserve = jax.jit(sharding.over_batch(jax.vmap(observe), mesh, (True, True)))
    shared_model = sharding.replicate(sim.model, mesh)
    t0 = time.perf_counter()
    runs = []
    compile_seconds = run_seconds = 0.0
    compiled = {}       # by the model's shapes (a grown neighbour capacity compiles again)

    def compiled_for(model, P, S, n_end):
        key = jax.tree_util.tree_structure(model), tuple(np.shape(a) for a in jax.tree_util.tree_leaves(model))
        if key not in compiled:
            nonlocal compile_seconds
            tc = time.perf_counter()
            compiled[key] = vadv.lower(model, P, S, n_end).compile()
            compile_seconds += time.perf_counter() - tc
        return compiled[key]

    for start in range(0, len(mem), batch):
        idx = list(range(start, min(start + batch, len(mem))))
        pad = sharding.pad_indices(idx, batch)
        P_host = stack([pars[i] for i in pad])
        P, n_end = sharding.shard((P_host, np.asarray([nsteps[i] for i in pad], np.int32)), mesh)
        S = vinit(P)
        sims = [sim] * len(pad)             # each member's Simulation (its model after updates)
        model = sharding.shard(stack([s_.model for s_ in sims]), mesh) if per_member else shared_model
        step_fn = compiled_for(model, P, S, n_end)
        obs0 = vobserve(P, S)
        obs0["step"] = S.step
        recs = [jax.tree_util.tree_map(lambda a: np.asarray(a)[:, None],
                                       jax.device_get(sharding.to_local(obs0)))]
        tb = time.perf_counter()
        n_end_host = np.asarray([nsteps[i] for i in pad])
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=int(n_end_host.sum()), unit="step", desc=f"sweep {start // batch + 1}")
        done_prev = 0
        while True:
            steps, err = (np.asarray(a) for a in sharding.to_local((S.step, S.error)))
            if per_member and np.any(err == ERR_DISTORTION):
                sims, S = _rereference_members(sims, P_host, sharding.to_local(S),
                                               np.flatnonzero(err == ERR_DISTORTION))
                model, S = sharding.shard((stack([s_.model for s_ in sims]), S), mesh)
                step_fn = compiled_for(model, P, S, n_end)
                continue
            if bar is not None:
                bar.update(int(steps.sum()) - done_prev)
                done_prev = int(steps.sum())
            if np.all((steps >= n_end_host) | (err != 0)):
                break
            S, rec = step_fn(model, P, S, n_end)
            recs.append(jax.device_get(sharding.to_local(rec)))
        if bar is not None:
            bar.close()
        wall_batch = time.perf_counter() - tb
        run_seconds += wall_batch
        S = sharding.to_local(S)
        allrec = jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=1), *recs)
        for j, i in enumerate(idx):
            st = jax.tree_util.tree_map(lambda a: a[j], S)
            ser = jax.tree_util.tree_map(lambda a: np.asarray(a)[j], allrec)
            s = np.asarray(ser["step"])
            keep = np.concatenate([[True], s[1:] > s[:-1]])
            ser = jax.tree_util.tree_map(lambda a: a[keep], ser)
            p_i = jax.tree_util.tree_map(lambda a: a[j], P_host)
            summ = make_summary(sims[j], p_i, st, ser, wall_batch / len(idx), compile_seconds,
                                int(st.step))
            if int(st.error) != 0:
                summ["error"] = describe_error(sims[j], st)
            runs.append({**mem[i], **summ})
    return SweepResult(runs=runs, wall_seconds=time.perf_counter() - t0,
                       compile_seconds=compile_seconds, batch=batch, devices=ndev,
                       run_seconds=run_seconds)
