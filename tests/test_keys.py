"""One typed source of configuration: every default lives with its key's schema
(jsph/core/keys.py), is a valid value of that key, and is not repeated anywhere in the package."""
from __future__ import annotations

import math
import pathlib
import re

import pytest

import jsph
from jsph.core import keys
from jsph.scenes import scene
from jsph.core.keys import KEYS, SceneError

PKG_DIR = pathlib.Path(jsph.__file__).parent


@pytest.mark.parametrize("key", [k for k, s in KEYS.items() if s.default is not None])
def test_every_default_is_a_valid_value_of_its_key(key):
    """The schema's own validation accepts each default unchanged (type, range, choices)."""
    d = KEYS[key].default
    assert scene.validate({key: d}) == {key: d}
    assert not KEYS[key].derived, "a key has either a default or a derived rule"


def test_every_key_says_where_its_value_comes_from():
    """A key has a default, a documented rule (derived), or is required; the help table shows
    which, so `jsph show --help-keys` answers "what do I get if I leave it out"."""
    table = keys.help_text().splitlines()
    assert table[0].split(" | ")[4] == "default"
    rows = {r.split(" | ")[0]: r.split(" | ") for r in table[2:]}
    assert set(rows) == set(KEYS)
    assert rows["contact.iterations"][4] == "100"
    assert rows["contact.solver"][4] == "'accelerated'"
    assert rows["adhesion.sigma_c"][4] == "inf"
    assert rows["impact.temperature"][4] == "material.T0"
    assert rows["discretization.spacing"][4] == "required"


def test_no_module_repeats_a_default():
    """No `.get("<key>", <literal>)` on a scene key in the package: the default would be a second
    copy of the schema's, free to drift from it (and from the help table)."""
    literal = r"(-?[0-9.]+(e-?[0-9]+)?|\"[^\"]*\"|'[^']*'|True|False|math\.inf|jnp\.inf)"
    pat = re.compile(r"\.get\(\s*[\"']([a-z_0-9]+\.[a-zA-Z_0-9]+)[\"']\s*,\s*" + literal + r"\s*\)")
    found = []
    for f in sorted(PKG_DIR.rglob("*.py")):
        for n, line in enumerate(f.read_text().splitlines(), 1):
            for m in pat.finditer(line):
                if m.group(1) in KEYS:
                    found.append(f"{f.name}:{n}: {m.group(0)}")
    assert not found, "defaults repeated outside keys.py:\n" + "\n".join(found)


def test_value_and_param_read_the_schema():
    assert keys.value({}, "contact.tolerance") == 1e-6
    assert keys.value({"contact.tolerance": 1e-8}, "contact.tolerance") == 1e-8
    assert keys.param({}, "adhesion.sigma_c") == math.inf
    assert keys.param({"adhesion.G_c": 0.3}, "adhesion.G_c") == 0.3
    assert keys.given({}, "impact.temperature") is None


def test_a_missing_required_key_is_named():
    """A scene that leaves out a key without a default stops with a message naming the key, its
    meaning and its allowed range, not a KeyError."""
    flat = jsph.load_scene("cylinder")
    del flat["material.E"]
    with pytest.raises(SceneError, match=r"material.E is required here and has no default.*"
                                         r"Young's modulus; allowed \(0, inf\] Pa"):
        jsph.build(flat)


def test_the_mie_gruneisen_defaults_are_the_keys():
    from jsph.physics import eos
    assert eos.STEINBERG_AL == {"material.c0": 5386.0, "material.s": 1.339, "material.gamma0": 1.97}
    assert all(KEYS[k].default == v for k, v in eos.STEINBERG_AL.items())
