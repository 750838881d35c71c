"""jsph against LAMMPS SMD (MACHDYN) on the same work, in one invocation (issue 7, item 1).

Two cases of the sphere-on-block scene (Al sphere R 12.5 um onto a 75 x 75 x 33.4 um Al block,
built-in base, no absorbing boundary, no adhesion):

- ``elastic``: 20 m/s, elastic (jsph: Saint Venant-Kirchhoff; SMD: linear hypoelastic);
- ``jc``: 500 m/s, Johnson-Cook (Table 2: A 148.4 MPa, B 345.5 MPa, N 0.183, C 0.001, pdot0 1),
  thermal softening off in jsph because LAMMPS SMD has none.

Both codes get the same particles (jsph's ParticleSet written to a LAMMPS data file), the same
kernel support, the same time step and the same number of steps. LAMMPS runs on 1 and 2 MPI ranks
(the mpich wheel's mpiexec). The JSON has particle-steps per second of each code, their ratio, and
the outcomes side by side: rebound velocity (impactor centre-of-mass velocity along +z at the
end), crater depth (largest downward displacement of the target's top layer at the end, the same
definition applied to both codes) and the maximum equivalent plastic strain.

    python benchmarks/vs_lammps.py                 # paper resolution (2.5 um, ~18k particles)
    python benchmarks/vs_lammps.py --quick         # 5 um, a few thousand particles, short runs
    python benchmarks/vs_lammps.py --spacing 3.5e-6 --cases elastic --ranks 1,2

Nothing is assumed of jsph's contact/plasticity modules beyond `jsph.build` / `jsph.run`: when
the scene cannot be built or run (a module not there yet, an unstable run), the jsph half records
the reason and the LAMMPS half still runs.
"""
from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import math
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
import time
import traceback

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"


def _load_smd():
    # Loaded by path: a plain `import lammps` must keep finding the LAMMPS wheel, not this folder.
    spec = importlib.util.spec_from_file_location("jsph_bench_smd", HERE / "lammps" / "smd.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


smd = _load_smd()


# --------------------------------------------------------------------------- machine
def _simd_path():
    """The native pair-loop variant jsph runs here (jsph.native.simd_path), or why none."""
    try:
        from jsph import native
        return native.simd_path()
    except Exception as e:  # pragma: no cover
        return f"unavailable: {e}"


def machine_info(shared_note: str | None = None) -> dict:
    """Cores, CPU model, memory, load and versions; `shared_note` says whether others ran."""
    cpu = "unknown"
    flags = ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name") and cpu == "unknown":
                cpu = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = line.split(":", 1)[1]
    except OSError:
        pass
    mem = None
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    try:
        import jax
        jax_version = jax.__version__
    except Exception:  # pragma: no cover
        jax_version = None
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True, timeout=10).stdout.strip() or None
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "jsph"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        if commit and dirty:
            commit += "+uncommitted"      # the jsph/ tree differs from the commit
    except Exception:
        commit = None
    return {"cpu_model": cpu, "logical_cores": os.cpu_count(), "memory_gib": mem,
            "avx512": "avx512f" in flags.split(), "avx2": "avx2" in flags.split(),
            "jsph_simd_path": _simd_path(), "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax_version, "jsph_commit": commit,
            "load_average_at_start": list(os.getloadavg()),
            "shared": shared_note is not None, "shared_note": shared_note,
            "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


# --------------------------------------------------------------------------- scenes
CASES = {
    # t_end: simulated time after the first contact (the free flight before it is added).
    # (SMD's penalty contact lasts > 60 ns at 2.5 um, ~35 ns at 3.5 um: 120 ns covers both codes.)
    "elastic": {"impact.velocity": 20.0, "material.plastic": False, "t_end": 1.2e-7},
    "jc": {"impact.velocity": 500.0, "material.plastic": True, "t_end": 8.0e-8},
}


def overrides(case: str, spacing: float, t_end: float, precision: str, contact: bool = True,
              record_every: int = 10) -> list[str]:
    c = CASES[case]
    return [f"impact.velocity={c['impact.velocity']}",
            f"material.plastic={str(c['material.plastic']).lower()}",
            "material.thermal_softening=false",          # LAMMPS SMD's JC has no thermal factor
            "adhesion.enabled=false", f"contact.enabled={str(contact).lower()}",
            "boundary.absorbing=false", "boundary.base=fixed",
            f"discretization.spacing={spacing!r}", f"run.t_end={t_end!r}",
            "geometry.gap=0.01",                          # contact from the first step on
            f"numerics.precision={precision}", f"run.record_every={record_every}",
            # SMD's elastic hourglass force is Ganzenmüller's projected one (benchmarks/lammps/smd.py
            # maps its coefficient), whatever jsph's default form
            'numerics.hourglass_form="ganzenmuller"',
            "run.chunk=500"]


def flat_scene(ov):
    import jsph
    return jsph.load_scene("sphere", ov)


def time_step(flat) -> tuple[float, int]:
    """jsph's own choice (build.choose_dt), in float64: run.cfl * spacing / (c_L + v)."""
    from jsph.scenes.build import choose_dt, elastic_speeds
    c_l, _ = elastic_speeds(flat)
    spacing = flat["discretization.spacing"] * flat.get("geometry.scale", 1.0)
    dt, _ = choose_dt(flat, spacing, c_l, flat["impact.velocity"])
    return dt, int(math.ceil(flat["run.t_end"] / dt - 1e-9))


def geometry_of(flat):
    """jsph's particles for the scene (built with contact off: placement does not depend on it)."""
    import jsph
    g = dict(flat)
    g["contact.enabled"] = False
    g["adhesion.enabled"] = False
    sim = jsph.build(g)
    m = sim.model
    return {"X": np.asarray(m.X, np.float64), "volume": np.asarray(m.volume, np.float64),
            "body": np.asarray(m.body), "fixed": np.asarray(m.fixed), "h": float(m.h),
            "spacing": float(m.spacing), "n": int(m.n), "neighbor_capacity": int(m.capacity),
            "bodies": sim.info["bodies"]}


def pinball_radius(flat, spacing) -> float:
    """jsph's pinball radius on a lattice (jsph/physics/contact/pinballs.py: R = s/2, or
    pinball_factor * s): SMD's contact radius is set to it, so the two codes' bodies touch at the
    same centre distance."""
    f = flat.get("contact.pinball_factor", 0.0)
    return f * spacing if f > 0 else 0.5 * spacing


def first_contact_time(geo, velocity, radius) -> float:
    """When the closest impactor/target pair reaches the touching distance 2 R [s]: at 20 m/s
    the lateral offset of the lattices alone costs tens of ns of free flight."""
    X, body, s = geo["X"], geo["body"], geo["spacing"]
    imp, tgt = X[body == 0], X[body == 1]
    low = imp[imp[:, 2] < imp[:, 2].min() + 0.5 * s]
    top = tgt[tgt[:, 2] > tgt[:, 2].max() - 0.5 * s]
    # Vertical closing only: distance^2 = dxy^2 + dz^2 reaches (2R)^2 at dz = sqrt((2R)^2 - dxy^2).
    dxy2 = np.sum((low[:, None, :2] - top[None, :, :2]) ** 2, axis=-1)
    dz = low[:, None, 2] - top[None, :, 2]
    ok = dxy2 < (2 * radius) ** 2
    travel = np.where(ok, dz - np.sqrt(np.where(ok, (2 * radius) ** 2 - dxy2, 0.0)), np.inf)
    return float(max(0.0, travel.min()) / velocity)


def scene_for(case, spacing, precision, after_contact=None, t_end=None, extra=(), record_every=10):
    """(flat, geo, overrides, t_first_contact) for a case: t_end is t_end if given, else the
    free flight to first contact plus `after_contact` (default CASES[case]["t_end"])."""
    ov = overrides(case, spacing, t_end or CASES[case]["t_end"], precision,
                   record_every=record_every) + list(extra)
    flat = flat_scene(ov)
    geo = geometry_of(flat)
    t_contact = first_contact_time(geo, flat["impact.velocity"], pinball_radius(flat, geo["spacing"]))
    if t_end is None:
        t_end = t_contact + (after_contact or CASES[case]["t_end"])
        ov = overrides(case, spacing, t_end, precision, record_every=record_every) + list(extra)
        flat = flat_scene(ov)
    return flat, geo, ov, t_contact


def crater_depth(X, x, body, spacing) -> float:
    """Largest downward displacement of the target's top layer (reference z > -spacing/4) [m]."""
    top = (np.asarray(body) == 1) & (np.asarray(X)[:, 2] > -0.25 * spacing)
    dz = np.asarray(x, np.float64)[top, 2] - np.asarray(X, np.float64)[top, 2]
    return float(max(0.0, -dz.min())) if dz.size else float("nan")


# --------------------------------------------------------------------------- the two codes
def run_lammps(case, flat, geo, dt, steps, ranks, workdir, contact_radius=None, timeout=3600):
    """One LAMMPS SMD run on `ranks` MPI ranks; returns its timing and outcomes."""
    X, body = geo["X"], geo["body"]
    v = np.zeros_like(X)
    v[body == 0, 2] = -flat["impact.velocity"]
    if contact_radius is None:
        contact_radius = pinball_radius(flat, geo["spacing"])
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    data = workdir / "particles.data"
    base_lo, base_hi, _ = smd.write_data(data, X, geo["volume"], body, geo["fixed"],
                                         flat["material.rho"], geo["h"], contact_radius, v)
    vals = smd.deck_values(flat, spacing=geo["spacing"], h=geo["h"], dt=dt, steps=steps,
                           data=data.name, result="result.txt", base_lo=base_lo, base_hi=base_hi,
                           thermo=max(1, steps // 50))
    out = smd.run(workdir, smd.render(vals), ranks=ranks, timeout=timeout)
    out["contact_radius"] = contact_radius
    out["deck"] = str(workdir / "in.impact")
    return out


def max_plastic(summary: dict, state) -> tuple[float | None, str | None]:
    """Max equivalent plastic strain from jsph's summary or plastic sub-state (names not fixed
    while jsph's plasticity module is being written, so look for the likely ones)."""
    for k in ("max_plastic_strain", "plastic_strain_max", "eps_p_max"):
        if k in summary and summary[k] is not None:
            return float(summary[k]), f"summary[{k!r}]"
    for k, v in summary.items():
        if "plastic" in k and "max" in k and isinstance(v, (int, float)):
            return float(v), f"summary[{k!r}]"
    for name, sub in (state.terms or {}).items():
        if isinstance(sub, dict):
            for k in ("eps_p", "ep", "plastic_strain", "peeq"):
                if k in sub:
                    return float(np.max(np.asarray(sub[k]))), f"state.terms[{name!r}][{k!r}]"
    return None, None


def run_jsph(flat, geo):
    import jax
    import jsph
    sim = jsph.build(flat)
    if sim.model.n != geo["n"]:
        raise RuntimeError(f"jsph built {sim.model.n} particles, the LAMMPS data has {geo['n']}")
    res = jsph.run(sim, progress=False, throw=False)
    s = res.summary
    x = np.asarray(jax.device_get(res.state.x))
    eps, src = max_plastic(s, res.state)
    return {"particles": s["particles"], "steps": s["steps"], "dt": s["dt"],
            "wall_seconds": s["wall_seconds"], "compile_seconds": s["compile_seconds"],
            "particle_steps_per_second": s["particle_steps_per_second"],
            "precision": s["precision"], "device": s["device"], "error": s.get("error"),
            "rebound_velocity": s.get("rebound_velocity"),
            "crater_depth": crater_depth(geo["X"], x, geo["body"], geo["spacing"]),
            "max_plastic_strain": eps, "max_plastic_strain_source": src,
            "energy_relative_drift": s.get("energy", {}).get("relative_drift"),
            "neighbor_capacity": int(sim.model.capacity), "terms": list(sim.model.terms),
            "record_every": flat.get("run.record_every")}


def run_jsph_no_contact(flat, geo, steps=200):
    """Throughput of jsph's step without the contact term (the impactor passes into the target,
    so this is a cost reference only, never an outcome)."""
    import jsph
    g = dict(flat)
    g["contact.enabled"] = False
    g["adhesion.enabled"] = False
    dt, _ = time_step(g)
    g["run.t_end"] = steps * dt
    sim = jsph.build(g)
    res = jsph.run(sim, progress=False, throw=False)
    s = res.summary
    return {"note": "contact term off: a cost reference for the SPH step only, not the same work",
            "particles": s["particles"], "steps": s["steps"], "wall_seconds": s["wall_seconds"],
            "compile_seconds": s["compile_seconds"],
            "particle_steps_per_second": s["particle_steps_per_second"],
            "precision": s["precision"], "error": s.get("error"), "terms": list(sim.model.terms)}


def _fail(e: BaseException) -> dict:
    return {"skipped": True, "reason": f"{type(e).__name__}: {e}",
            "traceback_tail": traceback.format_exc().strip().splitlines()[-6:]}


# --------------------------------------------------------------------------- main
def run_case(case, args, workroot) -> dict:
    flat, geo, ov, t_contact = scene_for(case, args.spacing, args.precision,
                                         t_end=args.t_end.get(case), record_every=args.record_every)
    out = {"scene": "sphere", "overrides": ov, "first_contact_time": t_contact}
    dt, steps = time_step(flat)
    out.update({"particles": geo["n"], "bodies": geo["bodies"], "spacing": geo["spacing"],
                "h": geo["h"], "kernel_support": 2 * geo["h"], "dt": dt, "steps": steps,
                "t_end": steps * dt, "neighbor_capacity": geo["neighbor_capacity"]})
    print(f"[{case}] {geo['n']} particles, dt {dt:.4g} s, {steps} steps", flush=True)

    if not args.skip_jsph:
        try:
            out["jsph"] = run_jsph(flat, geo)
            print(f"[{case}] jsph: {out['jsph']['particle_steps_per_second']:.4g} particle-steps/s",
                  flush=True)
        except Exception as e:  # noqa: BLE001 - the reason goes into the JSON
            out["jsph"] = _fail(e)
            print(f"[{case}] jsph skipped: {out['jsph']['reason']}", flush=True)
        if args.no_contact_reference:
            try:
                out["jsph_step_without_contact"] = run_jsph_no_contact(flat, geo)
                print(f"[{case}] jsph without contact: "
                      f"{out['jsph_step_without_contact']['particle_steps_per_second']:.4g} particle-steps/s",
                      flush=True)
            except Exception as e2:  # noqa: BLE001
                out["jsph_step_without_contact"] = _fail(e2)
    else:
        out["jsph"] = {"skipped": True, "reason": "--skip-jsph"}

    out["lammps"] = {}
    if not args.skip_lammps:
        for r in args.ranks:
            try:
                res = run_lammps(case, flat, geo, dt, steps, r, workroot / f"{case}_{r}rank",
                                 timeout=args.lammps_timeout)
                thermo = res.pop("thermo", {})
                res["history"] = {"time": thermo.get("Time"), "com_velocity_z": thermo.get("v_vz")}
                out["lammps"][str(r)] = res
                print(f"[{case}] LAMMPS {r} rank(s): {res['particle_steps_per_second']:.4g} "
                      f"particle-steps/s, loop {res['loop_seconds']:.3g} s", flush=True)
            except Exception as e:  # noqa: BLE001
                out["lammps"][str(r)] = _fail(e)
                print(f"[{case}] LAMMPS {r} rank(s) failed: {e}", flush=True)

    # Side by side.
    j = out.get("jsph", {})
    ratio, outcomes = {}, {}
    for r, lm in out["lammps"].items():
        if not lm.get("skipped") and not j.get("skipped") and j.get("particle_steps_per_second"):
            ratio[f"jsph_over_lammps_{r}rank"] = j["particle_steps_per_second"] / lm["particle_steps_per_second"]
    for key in ("rebound_velocity", "crater_depth", "max_plastic_strain"):
        row = {"jsph": None if j.get("skipped") else j.get(key)}
        for r, lm in out["lammps"].items():
            row[f"lammps_{r}rank"] = None if lm.get("skipped") else lm.get(key)
        outcomes[key] = row
    out["throughput_ratio"] = ratio
    out["outcomes"] = outcomes
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--spacing", type=float, default=2.5e-6, help="lattice spacing [m] (paper: 2.5e-6)")
    p.add_argument("--cases", default="elastic,jc")
    p.add_argument("--ranks", default="1,2", help="LAMMPS MPI rank counts")
    p.add_argument("--t-end-elastic", type=float, default=None,
                   help="simulated time [s] (default: first contact + 120 ns)")
    p.add_argument("--t-end-jc", type=float, default=None,
                   help="simulated time [s] (default: first contact + 80 ns)")
    p.add_argument("--precision", default="float32", choices=("float32", "float64"))
    p.add_argument("--record-every", type=int, default=10)
    p.add_argument("--quick", action="store_true",
                   help="5 um spacing, 35/40 ns after first contact: a smoke run")
    p.add_argument("--skip-jsph", action="store_true")
    p.add_argument("--skip-lammps", action="store_true")
    p.add_argument("--no-contact-reference", action=argparse.BooleanOptionalAction, default=True,
                   help="also time jsph's step with contact off (a cost reference, not the same work)")
    p.add_argument("--shared", default=None, metavar="NOTE",
                   help="say the machine was shared while timing (recorded in the JSON)")
    p.add_argument("--lammps-timeout", type=float, default=3600.0)
    p.add_argument("--workdir", default=None, help="keep LAMMPS decks/logs here (default: temp)")
    p.add_argument("--out", default=str(RESULTS / "vs_lammps.json"))
    a = p.parse_args(argv)
    if a.quick:
        a.spacing = 5e-6
        CASES["elastic"]["t_end"] = 3.5e-8
        CASES["jc"]["t_end"] = 4.0e-8
    a.t_end = {k: v for k, v in (("elastic", a.t_end_elastic), ("jc", a.t_end_jc)) if v}
    a.ranks = [int(r) for r in a.ranks.split(",") if r]
    a.cases = [c for c in a.cases.split(",") if c]
    return a


def main(argv=None):
    args = parse_args(argv)
    doc = {"benchmark": "jsph vs LAMMPS SMD, sphere-on-block impact", "issue": 7,
           "machine": machine_info(args.shared), "settings": {
               "spacing": args.spacing, "precision_jsph": args.precision, "precision_lammps": "float64",
               "ranks": args.ranks, "jsph_threads": "XLA CPU default (all cores)",
               "lammps_threads_per_rank": 1,
               "timing": "jsph: driver wall time without compilation (summary.wall_seconds); "
                         "LAMMPS: its 'Loop time' (setup excluded)",
               "parameter_mapping": smd.__doc__.split("Mapping of jsph's numerical parameters onto SMD's "
                                                      "(pair_smd_tlsph.cpp):")[-1].strip()}}
    try:
        doc["lammps_install"] = smd.check_install()
    except Exception as e:  # noqa: BLE001
        doc["lammps_install"] = {"error": str(e)}
        args.skip_lammps = True
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="jsph_vs_lammps_") as tmp:
        workroot = pathlib.Path(args.workdir or tmp)
        doc["cases"] = {}
        for case in args.cases:
            try:
                doc["cases"][case] = run_case(case, args, workroot)
            except Exception as e:  # noqa: BLE001
                doc["cases"][case] = _fail(e)
                print(f"[{case}] failed: {e}", flush=True)
    doc["machine"]["load_average_at_end"] = list(os.getloadavg())
    doc["total_seconds"] = time.perf_counter() - t0
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    print(f"wrote {out}")
    return doc


if __name__ == "__main__":
    main()
