"""The run file: one HDF5 file per run (h5py), an XDMF file beside it for ParaView, restart points.

`RunWriter` is fed by the host driver's ``on_chunk`` hook; `load(path)` reads a file back as a
nested dict of numpy arrays (re-exported as `jsph.load`). Layout of ``run.h5`` (SI units; every
dataset carries ``unit`` and ``description`` attributes, the root ``units`` attribute maps each
dataset path to its unit):

    /                       attributes: format = "jsph-run", format_version, jsph_version,
                            status ("running" | "complete" | "interrupted" | "failed"),
                            complete (bool), steps_done, t_done [s], n_steps, t_end [s], dt [s],
                            snapshot_every, chunk, record_every, checkpoint_every [steps],
                            particles, dim, n_bodies, impactor, precision, scene_name,
                            scene_toml (the resolved scene), error (str, "" if none),
                            summary (JSON, once finished), wall_seconds, units (JSON),
                            series_keys, series_tree (JSON: the structure of the records),
                            unit_system, stress_measure, created, command,
                            resumes, resumed_from (after `jsph run --resume`)
    /particles/             static per-particle data, shape (n, ...):
        body (n,) int32, X (n, d) reference positions [m], volume (n,) [m^d], mass (n,) [kg],
        surface (n,) uint8 0/1, fixed (n,) uint8 0/1, connectivity (n, 1) int32 (XDMF Polyvertex)
    /snapshots/             S snapshots, taken every `snapshot_every` steps plus the last step
                            (after a reference-configuration update, which ends a chunk early:
                            at the first chunk end past each multiple):
        step (S,) int32, time (S,) [s], x (S, n, d) [m], v (S, n, d) [m/s],
        stress (S, n, d, d) Cauchy stress [Pa] (sigma = P F^T / det F from the SPH sub-state),
        plastic_strain (S, n), temperature (S, n) [K]   (when the material law provides them),
        stuck (S, n) uint8                                (when the contact module provides it),
        and whatever a module's ``particle_fields(model, params, state)`` hook adds
    /series/                T recorded steps (every run.record_every steps, step 0 included):
        step (T,), t (T,) [s], kinetic (T, n_bodies) [J], internal (T, n_bodies) [J],
        momentum (T, n_bodies, d) [kg m/s], com_velocity (T, n_bodies, d) [m/s],
        work/<term> (T,) [J] work done on the system by each non-conservative term,
        impactor_velocity (T,) [m/s] (impactor centre-of-mass velocity along the impact axis,
        positive away from the target), total_energy (T,) [J], plus every diagnostic the
        active modules observe (stuck count, mean gap, adhesion energy ...), nested dicts as
        sub-groups
    /checkpoint/            the latest restart point (attributes step, t): state/<field path>
                            (the full State pytree) and params/<key> (the Params leaves)

Data are written and flushed after every chunk, so a file is readable while and after a run;
``status`` says whether it finished. A resumed run truncates /series and /snapshots to the
checkpoint's step and continues appending. The XDMF file (``run.xmf``) is rewritten (atomically)
whenever a snapshot is added: a temporal collection of Polyvertex grids whose data items point
into the HDF5 file through hyperslabs, readable by ParaView's XDMF reader with no plugin.
"""
from __future__ import annotations

import datetime
import json
import os
import pathlib
import tempfile

import h5py
import numpy as np

from .. import __version__
from ..physics import terms
from ..diagnostics import impactor_velocity as _impactor_velocity
from ..diagnostics import total_energy
from ..core.keys import value
from ..physics.model import masses
from ..scenes.scene import flatten
from .xdmf import xdmf_text

FORMAT = "jsph-run"
FORMAT_VERSION = 1
UNIT_SYSTEM = "SI: m, kg, s, Pa, J, K"
STRESS_MEASURE = "Cauchy (true) stress sigma = P F^T / det F, Pa"

# Units and meanings of known datasets (path relative to its group, without the group).
_UNITS = {
    "particles/body": ("", "body id (0 = impactor, 1 = target)"),
    "particles/X": ("m", "reference positions"),
    "particles/volume": ("m^d", "reference particle volume (m^3 in 3D, m^2 per unit depth in 2D)"),
    "particles/mass": ("kg", "particle mass"),
    "particles/surface": ("", "surface particle flag"),
    "particles/fixed": ("", "zero-displacement (built-in) particle flag"),
    "particles/connectivity": ("", "vertex index of each Polyvertex cell (XDMF topology)"),
    "snapshots/step": ("", "step index of the snapshot"),
    "snapshots/time": ("s", "simulated time of the snapshot"),
    "snapshots/x": ("m", "current positions"),
    "snapshots/v": ("m/s", "velocities"),
    "snapshots/stress": ("Pa", STRESS_MEASURE),
    "snapshots/plastic_strain": ("", "accumulated equivalent plastic strain"),
    "snapshots/temperature": ("K", "temperature"),
    "snapshots/stuck": ("", "1 where the particle is bonded to the other body by adhesion"),
    "series/step": ("", "step index"),
    "series/t": ("s", "simulated time"),
    "series/kinetic": ("J", "kinetic energy per body"),
    "series/internal": ("J", "stored internal (strain) energy per body"),
    "series/momentum": ("kg m/s", "linear momentum per body"),
    "series/com_velocity": ("m/s", "centre-of-mass velocity per body"),
    "series/impactor_velocity": ("m/s", "impactor centre-of-mass velocity along the impact axis "
                                        "(positive: away from the target)"),
    "series/substrate_velocity": ("m/s", "mass-weighted velocity of the target material beneath "
                                         "the impactor (jsph.physics.outcome)"),
    "series/substrate_gap": ("m", "lowest impactor particle minus the top of the substrate "
                                  "column beneath it, along the impact axis"),
    "series/impactor_spin": ("rad/s", "impactor angular velocity about its centre of mass"),
    "series/impactor_kinetic_rotational": ("J", "kinetic energy of the impactor's rigid spin"),
    "series/total_energy": ("J", "kinetic + stored - work done on the system (constant if exact)"),
}


def _unit_of(path: str) -> tuple[str, str]:
    """(unit, description) of a dataset path; diagnostics added by other modules are guessed
    from their names (energies and works in J, gaps and distances in m, counts unitless)."""
    if path in _UNITS:
        return _UNITS[path]
    name = path.rsplit("/", 1)[-1].lower()
    if path.startswith("series/work/"):
        return "J", f"work done on the system by {name}"
    if "energy" in name or name.startswith(("stored_", "work", "dissipat", "adhesion_")) \
            or name == "heat":
        return "J", name.replace("_", " ")
    if "gap" in name or "penetration" in name or "distance" in name:
        return "m", name.replace("_", " ")
    if "velocity" in name:
        return "m/s", name.replace("_", " ")
    if "von_mises" in name or "stress" in name or "pressure" in name:
        return "Pa", name.replace("_", " ")
    if "temperature" in name:
        return "K", name.replace("_", " ")
    if "force" in name:
        return "N", name.replace("_", " ")
    if "count" in name or name.startswith("n_"):
        return "", name.replace("_", " ")
    return "", name.replace("_", " ")


def _nest(flat: dict) -> dict:
    out: dict = {}
    for path, v in flat.items():
        parts = path.split("/")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = v
    return out


def write_atomic(path, text: str):
    """Write text to path through a temporary file in the same folder and rename, so a failure
    never leaves half a file (and a reader never sees one)."""
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)         # mkstemp makes 0600; give the usual file mode
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


# ---------------------------------------------------------------------------------------------
# Per-particle fields of a state
# ---------------------------------------------------------------------------------------------
def particle_fields(sim, params, state) -> dict:
    """numpy arrays (n, ...) of the snapshot fields available in this state: x, v, stress
    (Cauchy, from the SPH sub-state), plastic_strain, temperature, plus whatever the active
    terms' ``particle_fields(model, params, state) -> dict`` hooks return (`jsph.physics.terms`; contact
    gives stuck)."""
    import jax
    model = sim.model
    out = {"x": np.asarray(state.x), "v": np.asarray(state.v)}
    sub = jax.device_get(state.terms.get("sph", {}))
    F = sub.get("F")
    P = None
    for name in ("sigma", "cauchy", "stress"):            # a law that stores Cauchy stress
        if name in sub and np.shape(sub[name]) in ((model.n, model.dim, model.dim), (model.n, 3, 3)):
            out["stress"] = np.asarray(sub[name])
            break
    else:
        if "P" in sub:
            P = np.asarray(sub["P"])
        elif F is not None and terms.material_of(model).first_piola is not None:
            P = np.asarray(terms.material_of(model).first_piola(params, np.asarray(F)))
        if P is not None and F is not None:
            F = np.asarray(F)
            J = np.linalg.det(F)
            J = np.where(J == 0.0, 1.0, J)
            out["stress"] = (P @ np.swapaxes(F, -1, -2) / J[:, None, None]).astype(F.dtype)
    # jsph.physics.plasticity names the equivalent plastic strain p (with its rate pdot beside it)
    plastic_names = ("eps_p", "plastic_strain") + (("p",) if "pdot" in sub else ())
    for target, names in (("plastic_strain", plastic_names),
                          ("temperature", ("T", "temperature"))):
        for name in names:
            if name in sub and np.shape(sub[name]) == (model.n,):
                out[target] = np.asarray(sub[name])
                break
    for fn in terms.hooks(model, "particle_fields"):       # e.g. contact's 'stuck'
        out.update({k: np.asarray(v) for k, v in jax.device_get(fn(model, params, state)).items()})
    if "stuck" in out:
        out["stuck"] = np.asarray(out["stuck"]).astype(np.uint8)
    return out


def impactor_velocity(sim, com_velocity) -> np.ndarray:
    """(T,) impactor centre-of-mass velocity along the impact (last) axis, positive away from
    the target (the builder moves the impactor along -axis)."""
    return _impactor_velocity(np.asarray(com_velocity), sim.model.impactor)


# ---------------------------------------------------------------------------------------------
# State / Params <-> HDF5
# ---------------------------------------------------------------------------------------------
def _key_name(k) -> str:
    for attr in ("name", "key", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def state_paths(state) -> list:
    """[(path "terms/sph/F", leaf)] of a State pytree, in tree order."""
    import jax
    leaves, _ = jax.tree_util.tree_flatten_with_path(state)
    return [("/".join(_key_name(k) for k in path), leaf) for path, leaf in leaves]


def write_checkpoint(f: h5py.File, state, params, extra_attrs=None, model=None):
    """Replace /checkpoint by the given state and params, and the model's arrays when `model` is
    given (after a reference-configuration update the model is no longer the one the scene
    builds). Written under a temporary name and moved into place, so a failure while writing
    leaves the previous checkpoint intact."""
    import jax
    state = jax.device_get(state)
    tmp = "checkpoint_new"
    if tmp in f:
        del f[tmp]
    g = f.create_group(tmp)
    gs = g.create_group("state")
    for path, leaf in state_paths(state):
        gs.create_dataset(path, data=np.asarray(leaf))
    gp = g.create_group("params")
    for k, v in jax.device_get(params).items():
        gp.create_dataset(k, data=np.asarray(v))
    if model is not None:
        gm = g.create_group("model")
        for path, leaf in state_paths(jax.device_get(model)):
            gm.create_dataset(path, data=np.asarray(leaf))
    g.attrs["step"] = int(state.step)
    g.attrs["t"] = float(state.t)
    for k, v in (extra_attrs or {}).items():
        g.attrs[k] = v
    if "checkpoint" in f:
        del f["checkpoint"]
    f.move(tmp, "checkpoint")


def _read_group(g) -> dict:
    out = {}
    g.visititems(lambda name, obj: out.__setitem__(name, obj[()])
                 if isinstance(obj, h5py.Dataset) else None)
    return out


def read_checkpoint(path):
    """(attrs, {state path: array}, {param key: array}, {model path: array} or None) of the
    file's checkpoint, or None when it has none."""
    with h5py.File(path, "r") as f:
        if "checkpoint" not in f:
            return None
        g = f["checkpoint"]
        params = {k: g["params"][k][()] for k in g["params"]}
        model = _read_group(g["model"]) if "model" in g else None
        return {k: _attr(v) for k, v in g.attrs.items()}, _read_group(g["state"]), params, model


def _restore(template, arrays: dict, what: str, strict: bool):
    """`template`'s pytree with every leaf replaced by arrays[path]; with `strict` the shape and
    dtype of each must match the template's."""
    import jax
    import jax.numpy as jnp
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for path, leaf in leaves:
        name = "/".join(_key_name(k) for k in path)
        if name not in arrays:
            raise ValueError(f"checkpoint {what}has no {name!r}: written by a different model or version")
        a = np.asarray(arrays[name])
        if strict and (a.shape != tuple(leaf.shape) or a.dtype != leaf.dtype):
            raise ValueError(f"checkpoint {name!r} is {a.dtype}{list(a.shape)}, this model needs "
                             f"{leaf.dtype}{list(leaf.shape)}")
        out.append(jnp.asarray(a))
    return jax.tree_util.tree_unflatten(treedef, out)


def restore_model(template, arrays: dict):
    """The Model `template` (as the scene builds it) with its arrays replaced by a checkpoint's
    (a reference-configuration update may have changed them, capacities included: no shape
    check)."""
    return _restore(template, arrays, "model ", strict=False)


def restore_state(template, arrays: dict):
    """A State shaped like `template` (a State or its jax.eval_shape) with leaves from `arrays`
    ({path: numpy}); every path, shape and dtype must match."""
    return _restore(template, arrays, "", strict=True)


# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------
class RunWriter:
    """Writes one run into an HDF5 file through the driver's on_chunk hook.

    Use `RunWriter.create(path, sim, ...)` for a new file or `RunWriter.reopen(path, sim)` to
    append to a file being resumed from its checkpoint; then pass `on_chunk=writer.on_chunk`
    and `on_model=writer.set_sim` to `driver.run`, and call `writer.finish(state, status, ...)`
    at the end. The driver's chunk must divide `every` (see `cli.plan_output`)."""

    def __init__(self, f: h5py.File, path, sim, params):
        self.f, self.path, self.sim, self.params = f, pathlib.Path(path), sim, params
        a = f.attrs
        self.every = int(a["snapshot_every"])
        self.checkpoint_every = int(a["checkpoint_every"])
        self.last_step = int(a["steps_done"]) if "series/step" in f and len(f["series/step"]) else -1
        self.last_checkpoint = int(f["checkpoint"].attrs["step"]) if "checkpoint" in f else -1
        self.last_state = None
        self.xdmf_path = self.path.with_suffix(".xmf")

    # ---- opening ----
    @classmethod
    def create(cls, path, sim, params, *, every: int, chunk: int, record_every: int,
               checkpoint_every: int = 0, scene_toml: str = "", command: str = ""):
        path = pathlib.Path(path)
        f = h5py.File(path, "w")
        a = f.attrs
        a["format"], a["format_version"], a["jsph_version"] = FORMAT, FORMAT_VERSION, __version__
        a["status"], a["complete"], a["error"] = "running", False, ""
        a["steps_done"], a["t_done"], a["n_steps"] = 0, 0.0, int(sim.n_steps)
        a["t_end"] = float(value(sim.scene, "run.t_end"))
        a["dt"] = float(params["run.dt"])
        a["snapshot_every"], a["chunk"] = int(every), int(chunk)
        a["record_every"], a["checkpoint_every"] = int(record_every), int(checkpoint_every)
        m = sim.model
        a["particles"], a["dim"], a["n_bodies"], a["impactor"] = m.n, m.dim, m.n_bodies, m.impactor
        a["precision"] = str(np.dtype(sim.dtype))
        a["scene_name"] = value(sim.scene, "scene.name")
        a["scene_toml"] = scene_toml
        a["unit_system"], a["stress_measure"] = UNIT_SYSTEM, STRESS_MEASURE
        a["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        a["command"] = command
        a["wall_seconds"] = 0.0
        a["summary"] = ""
        g = f.create_group("particles")
        static = {"body": np.asarray(m.body, np.int32), "X": np.asarray(m.X),
                  "volume": np.asarray(m.volume), "mass": np.asarray(masses(m, params)),
                  # 0/1 bytes rather than HDF5's enum booleans, which XDMF readers cannot cast
                  "surface": np.asarray(m.surface, np.uint8), "fixed": np.asarray(m.fixed, np.uint8),
                  "connectivity": np.arange(m.n, dtype=np.int32)[:, None]}
        for k, v in static.items():
            g.create_dataset(k, data=v)
        f.create_group("snapshots")
        f.create_group("series")
        w = cls(f, path, sim, params)
        w._update_units()
        f.flush()
        return w

    @classmethod
    def reopen(cls, path, sim, params):
        """Open a file for resuming from its checkpoint: data recorded after the checkpoint's
        step are dropped (they will be recomputed identically)."""
        f = h5py.File(path, "r+")
        step = int(f["checkpoint"].attrs["step"]) if "checkpoint" in f else -1
        for group in ("series", "snapshots"):
            if group not in f or "step" not in f[group]:
                continue
            keep = int(np.sum(f[group]["step"][()] <= step))
            f[group].visititems(lambda name, obj: obj.resize(keep, axis=0)
                                if isinstance(obj, h5py.Dataset) else None)
        f.attrs["status"], f.attrs["complete"], f.attrs["error"] = "running", False, ""
        f.attrs["resumes"] = int(f.attrs.get("resumes", 0)) + 1
        f.attrs["resumed_from"] = max(step, 0)
        f.attrs["steps_done"] = max(step, 0)
        f.attrs["summary"] = ""
        if "checkpoint" in f:
            f.attrs["t_done"] = float(f["checkpoint"].attrs["t"])
        f.flush()
        w = cls(f, path, sim, params)
        w.last_step = step if "series/step" in f and len(f["series/step"]) else -1
        w.write_xdmf()
        return w

    # ---- appending ----
    def _append(self, group: str, name: str, value):
        value = np.asarray(value)
        g = self.f[group]
        if name not in g:
            chunk_rows = max(1, min(1024, (1 << 20) // max(value[0].nbytes, 1))) if value.ndim else 1
            g.create_dataset(name, data=value, maxshape=(None,) + value.shape[1:],
                             chunks=(chunk_rows,) + value.shape[1:])
            u, d = _unit_of(f"{group}/{name}")
            g[name].attrs["unit"], g[name].attrs["description"] = u, d
            self._units_dirty = True
        else:
            ds = g[name]
            n0 = ds.shape[0]
            ds.resize(n0 + value.shape[0], axis=0)
            ds[n0:] = value

    def on_chunk(self, state, rec):
        """The driver hook: append the chunk's records, take the snapshots and checkpoint that
        fall due, flush."""
        self._units_dirty = False
        rec_nested, rec = rec, flatten(rec, sep="/")
        steps = np.asarray(rec["step"])
        new = steps > self.last_step
        if new.any():
            rows = {k: np.asarray(v)[new] for k, v in rec.items()}
            rows["step"] = rows["step"].astype(np.int32)
            if "series_keys" not in self.f.attrs:
                self.f.attrs["series_keys"] = json.dumps(sorted(rows))
                # the nesting, empty dicts included (a scene without dissipative terms records
                # work = {}), so that raw_series rebuilds exactly what the driver produced
                self.f.attrs["series_tree"] = json.dumps(_skeleton(rec_nested))
            for k, v in rows.items():
                self._append("series", k, v)
            if "com_velocity" in rows:
                self._append("series", "impactor_velocity", impactor_velocity(self.sim, rows["com_velocity"]))
            if "kinetic" in rows:
                import jax
                nested = jax.tree_util.tree_map(lambda a: np.asarray(a)[new], rec_nested)
                self._append("series", "total_energy", np.asarray(total_energy(nested)))
            self.last_step = int(steps[new].max())
        step = int(state.step)
        self.last_state = state
        # Chunk ends fall on multiples of `every` (the chunk divides it) unless a host-side
        # reference update cut a chunk short: then the first chunk end past each multiple.
        g = self.f["snapshots"]
        last_snap = int(g["step"][-1]) if "step" in g and len(g["step"]) else -1
        if step // self.every > last_snap // self.every or step >= self.sim.n_steps:
            self.snapshot(state)
        # A chunk that ended on an error bit (e.g. the distortion that triggers a reference
        # update) is not a restart point: the next clean chunk end takes the checkpoint.
        if (self.checkpoint_every and int(state.error) == 0 and step // self.checkpoint_every
                > max(self.last_checkpoint, 0) // self.checkpoint_every and step < self.sim.n_steps):
            self.checkpoint(state)
        self.f.attrs["steps_done"] = step
        self.f.attrs["t_done"] = float(state.t)
        if self._units_dirty:
            self._update_units()
        self.f.flush()

    def snapshot(self, state):
        step = int(state.step)
        g = self.f["snapshots"]
        if "step" in g and len(g["step"]) and int(g["step"][-1]) >= step:
            return
        fields = particle_fields(self.sim, self.params, state)
        self._units_dirty = getattr(self, "_units_dirty", False)
        self._append("snapshots", "step", np.asarray([step], np.int32))
        self._append("snapshots", "time", np.asarray([float(state.t)]))
        for k, v in fields.items():
            self._append("snapshots", k, np.asarray(v)[None])
        self.write_xdmf()

    def set_sim(self, sim):
        """The driver's on_model hook: the model changed (reference-configuration update)."""
        self.sim = sim

    def checkpoint(self, state):
        n_ref = int(self.sim.info.get("rereferences", 0))
        attrs = {"chunk": self.f.attrs["chunk"], "record_every": self.f.attrs["record_every"],
                 "rereferences": n_ref}
        if "min_reference_pair_over_spacing" in self.sim.info:
            attrs["min_reference_pair_over_spacing"] = float(self.sim.info["min_reference_pair_over_spacing"])
        write_checkpoint(self.f, state, self.params, attrs,
                         model=self.sim.model if n_ref else None)
        self.last_checkpoint = int(state.step)
        self.f.flush()

    def _update_units(self):
        units = {}

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and not name.startswith("checkpoint"):
                units[name] = obj.attrs.get("unit", _unit_of(name)[0])
        self.f.visititems(visit)
        self.f.attrs["units"] = json.dumps(units, sort_keys=True)

    def raw_series(self) -> dict:
        """The series recorded so far, with the driver's keys (nested), from the open file."""
        return _fill(json.loads(self.f.attrs["series_tree"]), self.f["series"])

    # ---- closing ----
    def finish(self, state=None, status: str = "complete", *, summary: dict | None = None,
               error: str = "", wall_seconds: float = 0.0, checkpoint: bool = True):
        """Take the final snapshot and restart point, record status/summary and close.
        status: "complete", "interrupted" or "failed"."""
        try:
            state = state if state is not None else self.last_state
            if state is not None:
                self.snapshot(state)      # the last state (for a failed run: the failing one)
                # a state carrying an error bit (failed, or aborted before a pending reference
                # update) is no restart point: the previous checkpoint stays
                if checkpoint and status != "failed" and int(state.error) == 0:
                    self.checkpoint(state)
                self.f.attrs["steps_done"] = int(state.step)
                self.f.attrs["t_done"] = float(state.t)
            self.f.attrs["wall_seconds"] = float(self.f.attrs.get("wall_seconds", 0.0)) + wall_seconds
            if summary is not None:
                self.f.attrs["summary"] = json.dumps(summary, default=float)
            self.f.attrs["error"] = error or ""
            self._update_units()
            self.write_xdmf()
            # `complete` is set last: a file whose writer died half-way never claims it.
            self.f.attrs["status"] = status
            self.f.attrs["complete"] = status == "complete"
            self.f.flush()
        finally:
            self.close()

    def close(self):
        if self.f.id.valid:
            self.f.close()

    # ---- XDMF ----
    def write_xdmf(self):
        write_atomic(self.xdmf_path, xdmf_text(self.f, self.path.name))


# ---------------------------------------------------------------------------------------------
# Reader
# ---------------------------------------------------------------------------------------------
def _attr(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def load(path, *, checkpoint: bool = False) -> dict:
    """Read a run file into a nested dict of numpy arrays:

        {"attrs": {...root attributes...}, "status": str, "complete": bool,
         "scene": {flat scene}, "summary": dict | None,
         "particles": {...}, "snapshots": {...}, "series": {..., "work": {...}},
         "units": {dataset path: unit}, "checkpoint": {...} (only with checkpoint=True)}

    A file that did not finish says so in "status" ("running", "interrupted", "failed").
    The file is opened without HDF5's file lock, so a run can be looked at while it writes (what
    was flushed at the last chunk end is readable)."""
    import tomllib
    out: dict = {}
    with h5py.File(path, "r", locking=False) as f:
        if f.attrs.get("format") != FORMAT:
            raise ValueError(f"{path}: not a jsph run file (format attribute "
                             f"{_attr(f.attrs.get('format'))!r})")
        attrs = {k: _attr(v) for k, v in f.attrs.items()}
        out["attrs"] = attrs
        out["status"] = attrs.get("status")
        out["complete"] = bool(attrs.get("complete"))
        out["scene"] = tomllib.loads(attrs["scene_toml"]) if attrs.get("scene_toml") else {}
        out["summary"] = json.loads(attrs["summary"]) if attrs.get("summary") else None
        out["units"] = json.loads(attrs["units"]) if attrs.get("units") else {}
        for group in ("particles", "snapshots", "series"):
            out[group] = _nest(_read_group(f[group])) if group in f else {}
        if checkpoint and "checkpoint" in f:
            g = f["checkpoint"]
            out["checkpoint"] = {"attrs": {k: _attr(v) for k, v in g.attrs.items()},
                                 "state": _nest(_read_group(g["state"])),
                                 "params": {k: g["params"][k][()] for k in g["params"]}}
            if "model" in g:
                out["checkpoint"]["model"] = _nest(_read_group(g["model"]))
    return out


def _skeleton(d: dict) -> dict:
    return {k: _skeleton(v) if isinstance(v, dict) else None for k, v in d.items()}


def _fill(tree: dict, g) -> dict:
    return {k: _fill(v, g[k] if k in g else {}) if isinstance(v, dict) else g[k][()]
            for k, v in tree.items()}
