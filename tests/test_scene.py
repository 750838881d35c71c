"""Scene files: TOML round trip, key documentation, and the one-line messages of bad input.

No simulation is compiled here: everything is checked at load/validate time.
"""
import tomllib

import pytest

from jsph.cli import cli
from jsph.core import keys
from jsph.scenes import scene


@pytest.mark.parametrize("name", scene.builtin_names())
def test_dumps_round_trip_is_exact(name, tmp_path):
    """`jsph show NAME > f.toml` then loading f.toml gives back exactly the same flat scene."""
    flat = scene.load(name)
    path = tmp_path / "my.toml"
    path.write_text(scene.dumps(flat))
    assert scene.load(str(path)) == flat


def test_dumps_keeps_overrides_and_special_values(tmp_path):
    flat = scene.load("cylinder", ["impact.velocity=612.5", "discretization.spacing=3.3e-6",
                                   "adhesion.sigma_c=inf", "material.plastic=false"])
    text = scene.dumps(flat)
    doc = tomllib.loads(text)              # valid TOML
    assert doc["impact"]["velocity"] == 612.5
    assert doc["discretization"]["spacing"] == 3.3e-6
    assert doc["adhesion"]["sigma_c"] == float("inf")
    path = tmp_path / "s.toml"
    path.write_text(text)
    assert scene.load(str(path)) == flat


def test_help_keys_lists_every_key_with_unit_and_range(capsys):
    assert cli.main(["show", "--help-keys"]) == 0
    out = capsys.readouterr().out
    lines = {line.split(" | ")[0]: line for line in out.splitlines()[2:]}
    assert set(lines) == set(keys.KEYS)
    assert "| Pa | (0, inf] |" in lines["material.E"]
    assert "| m/s |" in lines["impact.velocity"]
    assert "(-1, 0.5)" in lines["material.nu"]


@pytest.mark.parametrize("override, words", [
    ("materail.E=7e10", ["unknown key 'materail.E'", "did you mean 'material.E'"]),
    ("material.E=abc", ["material.E = 'abc'", "expected a number", "Pa"]),
    ("material.E=true", ["material.E = True", "expected a number"]),
    ("material.E=0", ["material.E = 0.0", "out of range", "(0, inf]", "Pa"]),
    ("material.rho=-2700", ["material.rho = -2700.0", "out of range", "(0, inf]", "kg/m^3"]),
    ("material.nu=0.5", ["material.nu = 0.5", "out of range", "(-1, 0.5)", "incompressible"]),
    ("material.nu=0.7", ["material.nu = 0.7", "(-1, 0.5)"]),
    ("impact.velocity=-600", ["impact.velocity = -600.0", "(0, inf] m/s", "must move toward the target"]),
    ("impact.velocity=0", ["impact.velocity = 0.0", "must move toward the target"]),
    ("discretization.lattice=fcc", ["discretization.lattice = 'fcc'", "'sc'", "'hcp'"]),
    ("run.chunk=2.5", ["run.chunk = 2.5", "expected an integer"]),
    ("impact.velocity", ["--set expects KEY=VALUE"]),
])
def test_bad_scene_values_name_key_value_and_range(override, words, capsys, tmp_path):
    out = tmp_path / "run.h5"
    summary = tmp_path / "s.json"
    code = cli.main(["run", "cylinder", "--set", override, "--out", str(out),
                     "--summary", str(summary)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("jsph: error: ")
    for w in words:
        assert w in err, (w, err)
    assert "Traceback" not in err
    assert not out.exists() and not summary.exists()
    assert list(tmp_path.iterdir()) == []


def test_bad_toml_file_and_missing_scene(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[material\nE = 1\n")
    assert cli.main(["run", str(bad)]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert cli.main(["run", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err
    assert "neither a built-in scene" in err and "cylinder" in err


def test_missing_required_key_is_one_line(tmp_path, capsys):
    flat = scene.load("cylinder")
    del flat["material.E"]
    path = tmp_path / "noE.toml"
    path.write_text(scene.dumps(flat))
    assert cli.main(["run", str(path)]) == 2
    err = capsys.readouterr().err
    assert "material.E" in err and "Pa" in err and err.count("\n") == 1


def test_debug_shows_the_exception():
    with pytest.raises(scene.SceneError, match="material.nu"):
        cli.main(["--debug", "run", "cylinder", "--set", "material.nu=0.5"])
    with pytest.raises(scene.SceneError, match="material.nu"):
        cli.main(["run", "cylinder", "--set", "material.nu=0.5", "--debug"])
