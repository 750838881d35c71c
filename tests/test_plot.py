"""`jsph plot` on a run file and on a sweep JSON writes non-empty PNGs."""
import json

import pytest

from jsph.cli import cli

PNG = b"\x89PNG\r\n\x1a\n"


def _png(path):
    data = open(path, "rb").read()
    return data[:8] == PNG and len(data) > 5000


def test_plot_run_file(tmp_path, capsys):
    out = tmp_path / "run.h5"
    code = cli.main(["run", "cylinder", "--set", "adhesion.enabled=false", "--set", "contact.enabled=false",
                     "--set", "discretization.spacing=5e-6", "--set", "run.t_end=2e-9",
                     "--set", "numerics.hourglass=0", "--set", "numerics.visc_alpha=0",
                     "--out", str(out), "--quiet"])
    assert code == 0
    capsys.readouterr()
    assert cli.main(["plot", str(out), "--out-dir", str(tmp_path / "png")]) == 0
    written = capsys.readouterr().out.split()
    names = sorted(p.rsplit("/", 1)[-1] for p in written)
    assert names == ["run_energy.png", "run_velocity.png"]     # no contact: no contact plot
    assert all(_png(p) for p in written)


def test_plot_sweep_json(tmp_path, capsys):
    """A synthetic sweep in the documented format (Table 3 layout: velocity x G_C)."""
    runs = []
    for v in (100.0, 300.0, 500.0, 700.0):
        for g in (0.002, 0.02, 0.05):
            frac = 0.2 if (g >= 0.02 and 300.0 <= v <= 500.0) or g == 0.05 else 0.0
            if (v, g) == (700.0, 0.05):     # a member that failed: no outcome, an error
                runs.append({"impact.velocity": v, "adhesion.G_c": g, "error": "step 9: overflow"})
                continue
            runs.append({"impact.velocity": v, "adhesion.G_c": g, "stuck_fraction": frac,
                         "sticks": frac > 0.01, "rebound_velocity": -1.0,
                         "outcome": "stick" if frac > 0.01 else "bounce"})
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps({"wall_seconds": 1.0, "runs": runs}))
    assert cli.main(["plot", str(path)]) == 0
    written = capsys.readouterr().out.split()
    assert sorted(p.rsplit("/", 1)[-1] for p in written) == ["sweep_stuck.png", "sweep_window.png"]
    assert all(_png(p) for p in written)


@pytest.mark.parametrize("content, words", [
    ("{not json", "not valid JSON"),
    (json.dumps({"runs": []}), "no 'runs' list"),
    (json.dumps({"runs": [{"adhesion.G_c": 0.02, "stuck_fraction": 0.0}]}), "impact.velocity"),
])
def test_plot_bad_input(tmp_path, capsys, content, words):
    path = tmp_path / "s.json"
    path.write_text(content)
    assert cli.main(["plot", str(path)]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1
    assert not list(tmp_path.glob("*.png"))
    assert cli.main(["plot", str(tmp_path / "missing.h5")]) == 2
    assert "no such file" in capsys.readouterr().err
