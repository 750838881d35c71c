"""Run LAMMPS SMD (MACHDYN) on the particles of a jsph Model: write the data file, render the deck,
launch `lmp` under the mpich wheel's `mpiexec` on 1..n ranks, parse the timing and the outcomes.

Install (see docs/benchmarks.md): ``pip install -e .[bench]`` (the PyPI wheels ``lammps`` and
``mpich``). The ``lammps`` wheel's liblammps.so links against ``libmpi.so.12``, which the ``mpich``
wheel installs into ``<venv>/lib``; that folder must be on ``LD_LIBRARY_PATH``. `lammps_env()` does
this for the subprocesses started here, so nothing needs exporting by hand.

Mapping of jsph's numerical parameters onto SMD's (pair_smd_tlsph.cpp):
- kernel: SMD's per-atom ``radius`` is half the pair cutoff (the kernel support is
  radius_i + radius_j), so radius = jsph's h (support 2h). SMD uses its spiky kernel, jsph the
  cubic spline of Eq. (6): the supports agree, the shapes do not.
- hourglass: SMD's elastic hourglass force is hg * (gamma.e / 2) * E V_i V_j W / R^2 with
  gamma = (F_i + F_j)/2 X - x; jsph's Ganzenmüller term (sph.hourglass_force) is
  alpha * (gamma.e) * E V_i V_j W / R^2 with the same gamma, so hg = 2 alpha.
- viscosity: SMD's mu_ij uses the support radius (2h) where jsph uses h, so Q1 = alpha / 2 and
  Q2 = beta / 4 give the same Pi_ij for the same pair.
- elasticity: *EOS_LINEAR + *STRENGTH_LINEAR, SMD's hypoelastic linear model (pressure and
  deviatoric stress integrated from the rate of deformation). jsph's elastic default is Saint
  Venant-Kirchhoff; SMD's SVK card *LINEAR_DEFGRAD is deactivated in LAMMPS 2025 ("only for
  debugging purposes"). At the 20 m/s impact the strains are ~1e-3, where the two agree to
  second order.
- Johnson-Cook: *EOS_LINEAR + *JOHNSON_COOK A B N C pdot0 T0 Tmelt M. SMD leaves the thermal
  factor commented out in its source, so T0/Tmelt/M have no effect and jsph must run with
  material.thermal_softening = false.
- contact: smd/hertz between the two bodies (penalty, no damping, no adhesion), contact radius
  spacing/2 so that pinballs touch at one spacing (jsph's initial placement), stiffness E.
"""
from __future__ import annotations

import importlib.metadata
import os
import pathlib
import re
import shutil
import subprocess
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
TEMPLATE = HERE / "impact.lmp"


# --------------------------------------------------------------------------- installation
def mpich_lib_dir() -> pathlib.Path | None:
    """The folder holding the mpich wheel's libmpi.so.12 (normally <venv>/lib)."""
    try:
        files = importlib.metadata.distribution("mpich").files or []
    except importlib.metadata.PackageNotFoundError:
        return None
    for f in files:
        if f.name == "libmpi.so.12":
            return pathlib.Path(f.locate()).resolve().parent
    return None


def _script(name: str) -> str | None:
    cand = pathlib.Path(sys.executable).parent / name
    return str(cand) if cand.exists() else shutil.which(name)


def lammps_env() -> dict:
    env = dict(os.environ)
    lib = mpich_lib_dir()
    if lib is not None:
        env["LD_LIBRARY_PATH"] = f"{lib}:{env['LD_LIBRARY_PATH']}" if env.get("LD_LIBRARY_PATH") else str(lib)
    # One thread per MPI rank: OpenMP gives nothing for the SMD styles, and it would oversubscribe.
    env["OMP_NUM_THREADS"] = "1"
    return env


def check_install() -> dict:
    """Versions and whether MACHDYN is compiled in; raises RuntimeError naming what is missing."""
    lmp, mpiexec = _script("lmp"), _script("mpiexec")
    if lmp is None:
        raise RuntimeError("LAMMPS not installed: pip install lammps mpich (or pip install -e .[bench])")
    if mpiexec is None or mpich_lib_dir() is None:
        raise RuntimeError("mpich wheel not installed (it provides libmpi.so.12 and mpiexec): pip install mpich")
    code = ("from lammps import lammps; l = lammps(cmdargs=['-log', 'none', '-screen', 'none']); "
            "print(l.version()); print(' '.join(l.installed_packages))")
    out = subprocess.run([sys.executable, "-c", code], env=lammps_env(), capture_output=True, text=True,
                         timeout=120)
    if out.returncode != 0:
        raise RuntimeError(f"cannot load liblammps: {out.stderr.strip()[-500:]}")
    version, packages = out.stdout.strip().splitlines()[-2:]
    if "MACHDYN" not in packages.split():
        raise RuntimeError("this LAMMPS build lacks the MACHDYN (SMD) package")
    return {"lammps_version": version, "lammps_wheel": importlib.metadata.version("lammps"),
            "mpich_wheel": importlib.metadata.version("mpich"), "lmp": lmp, "mpiexec": mpiexec,
            "libmpi_dir": str(mpich_lib_dir()), "MACHDYN": True}


# --------------------------------------------------------------------------- input
def write_data(path, X, volume, body, fixed, rho, kernel_radius, contact_radius, velocity):
    """LAMMPS data file (atom_style smd: id type mol volume mass kradius cradius x0 y0 z0 x y z).

    X (n, 3) [m], volume (n,) [m^3], body (n,) 0 = impactor / 1 = target, fixed (n,) bool,
    velocity (n, 3) [m/s]. Atoms are ordered impactor, free target, fixed target so that the
    fixed base is one id range. Returns (base_lo, base_hi, order) with order the jsph index of
    each LAMMPS atom id - 1."""
    X = np.asarray(X, np.float64)
    vol = np.asarray(volume, np.float64)
    body = np.asarray(body)
    fixed = np.asarray(fixed, bool)
    vel = np.asarray(velocity, np.float64)
    key = np.where(body == 0, 0, np.where(fixed, 2, 1))
    order = np.argsort(key, kind="stable")
    n = len(order)
    base = np.nonzero(key[order] == 2)[0]
    base_lo, base_hi = (int(base[0]) + 1, int(base[-1]) + 1) if len(base) else (n + 1, n + 1)
    pad = 4.0 * kernel_radius
    lo, hi = X.min(0) - pad, X.max(0) + pad
    with open(path, "w") as f:
        f.write("LAMMPS data file written by jsph benchmarks/lammps/smd.py\n\n")
        f.write(f"{n} atoms\n2 atom types\n\n")
        for a, name in enumerate("xyz"):
            f.write(f"{lo[a]:.12e} {hi[a]:.12e} {name}lo {name}hi\n")
        f.write("\nAtoms # smd\n\n")
        for k, i in enumerate(order):
            t = int(body[i]) + 1
            x = X[i]
            f.write(f"{k + 1} {t} {t} {vol[i]:.12e} {rho * vol[i]:.12e} {kernel_radius:.12e} "
                    f"{contact_radius:.12e} {x[0]:.12e} {x[1]:.12e} {x[2]:.12e} "
                    f"{x[0]:.12e} {x[1]:.12e} {x[2]:.12e}\n")
        f.write("\nVelocities\n\n")
        for k, i in enumerate(order):
            v = vel[i]
            f.write(f"{k + 1} {v[0]:.12e} {v[1]:.12e} {v[2]:.12e}\n")
    return base_lo, base_hi, order


def material_cards(plastic: bool, flat: dict) -> str:
    if not plastic:
        # *LINEAR_DEFGRAD (Saint Venant-Kirchhoff) is "only for debugging and currently
        # deactivated" in LAMMPS 2025; the supported elastic model is the linear rate form.
        return "*EOS_LINEAR *STRENGTH_LINEAR"
    jc = [flat[f"material.{k}"] for k in ("A", "B", "N", "C", "pdot0", "T0", "T_melt", "M")]
    return "*EOS_LINEAR *JOHNSON_COOK " + " ".join(f"{v:.10g}" for v in jc)


def render(values: dict, template=TEMPLATE) -> str:
    text = pathlib.Path(template).read_text()
    for k, v in values.items():
        text = text.replace(f"@{k}@", v if isinstance(v, str) else f"{v:.12g}")
    left = re.findall(r"@(\w+)@", text)
    if left:
        raise ValueError(f"deck placeholders without a value: {sorted(set(left))}")
    return text


def deck_values(flat: dict, *, spacing, h, dt, steps, data, result, base_lo, base_hi, thermo=100):
    """Values for impact.lmp from a jsph flat scene (see the module docstring for the mapping)."""
    return {
        "skin": 0.5 * spacing, "data": str(data), "result": str(result), "spacing": spacing,
        "base_lo": str(base_lo), "base_hi": str(base_hi), "contact_scale": 1.0,
        "rho": flat["material.rho"], "E": flat["material.E"], "nu": flat["material.nu"],
        "q1": 0.5 * flat.get("numerics.visc_alpha", 0.0),
        "q2": 0.25 * flat.get("numerics.visc_beta", 0.0),
        "hg": 2.0 * flat.get("numerics.hourglass", 0.0), "cp": flat.get("material.cp", 904.0),
        "material_cards": material_cards(flat.get("material.plastic", False), flat),
        "k_contact": flat["material.E"], "dt": dt, "steps": str(int(steps)),
        "thermo": str(int(thermo)),
    }


# --------------------------------------------------------------------------- run
LOOP_RE = re.compile(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms")
LAMBDA_RE = re.compile(r"Lame constant lambda\s*:\s*([0-9.eE+-]+)")


def run(workdir, deck_text: str, ranks: int = 1, timeout: float = 1800.0) -> dict:
    """Run the deck with `mpiexec -n ranks lmp`; returns timing and outcomes.

    loop_seconds is LAMMPS's own 'Loop time' (the time-stepping loop, setup excluded), the figure
    compared with jsph's wall time without compilation."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    deck = workdir / "in.impact"
    deck.write_text(deck_text)
    log = workdir / f"log.{ranks}.lammps"
    cmd = [_script("mpiexec"), "-n", str(ranks), _script("lmp"), "-in", deck.name, "-log", log.name,
           "-screen", "none"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=workdir, env=lammps_env(), capture_output=True, text=True,
                          timeout=timeout)
    wall = time.perf_counter() - t0
    text = log.read_text() if log.exists() else ""
    if proc.returncode != 0:
        tail = "\n".join((text or proc.stdout + proc.stderr).strip().splitlines()[-15:])
        raise RuntimeError(f"LAMMPS failed on {ranks} rank(s) (exit {proc.returncode}):\n{tail}")
    m = LOOP_RE.findall(text)
    if not m:
        raise RuntimeError(f"no 'Loop time' line in {log}")
    loop, procs, steps, atoms = m[-1]
    loop, steps, atoms = float(loop), int(steps), int(atoms)
    out = {"ranks": int(procs), "loop_seconds": loop, "wall_seconds": wall, "steps": steps,
           "atoms": atoms, "particle_steps_per_second": atoms * steps / loop if loop > 0 else None,
           "log": str(log)}
    lam = LAMBDA_RE.findall(text)
    if lam:
        out["lame_lambda_used"] = float(lam[0])
    res = workdir / "result.txt"
    for line in res.read_text().splitlines():
        k, v = line.split()
        out[k] = float(v)
    out["thermo"] = parse_thermo(text)
    return out


def parse_thermo(text: str) -> dict:
    """The last run's thermo table (columns step time v_vz v_crater v_eplmax ke) as lists."""
    lines = text.splitlines()
    start = [i for i, s in enumerate(lines) if s.split()[:2] == ["Step", "Time"]]
    if not start:
        return {}
    i = start[-1]
    cols = lines[i].split()
    rows = []
    for s in lines[i + 1:]:
        parts = s.split()
        if len(parts) != len(cols):
            break
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            break
    arr = np.asarray(rows)
    return {c: arr[:, k].tolist() for k, c in enumerate(cols)} if len(rows) else {}
