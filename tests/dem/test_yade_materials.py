"""CpmMat (YADE's concrete law) in the backend-neutral scene: fields, codec form, and the builtin refusal.
Pure Python, no YADE needed (the CpmMat physics on YADE: tests/dem/test_yade_scenes.py)."""
from __future__ import annotations

import pytest

from apps.dem_app.scene import BACKEND_MATERIALS, Material, Scene, Spheres, check_supported
from mupif_lite import codec
from mupif_lite.errors import InvalidInput


def cpm_scene() -> Scene:
    return Scene(materials=[Material(), Material(type="CpmMat", young=3e10, sigma_t=2e6, rel_ductility=5.0)],
                 spheres=Spheres([[0, 0, 0], [0.02, 0, 0]], [0.01, 0.01], material=[1, 1]))


def test_cpm_material_defaults_and_codec_round_trip():
    m = Material(type="CpmMat")
    assert (m.sigma_t, m.eps_crack_onset, m.rel_ductility, m.never_damage, m.bond_factor) == (3.5e6, 1e-4, 30.0, False, 1.0)
    back = Scene.from_dict(codec.decode(codec.encode(cpm_scene().to_dict())))
    assert back.materials[1] == cpm_scene().materials[1]


@pytest.mark.parametrize("field,value", [("sigma_t", 0.0), ("eps_crack_onset", -1e-4), ("rel_ductility", 0.0),
                                         ("bond_factor", 0.9)])
def test_bad_cpm_fields_are_named(field, value):
    with pytest.raises(InvalidInput, match=f"Material.{field}"):
        Material(type="CpmMat", **{field: value})


def test_builtin_refuses_cpm_and_names_the_yade_backend():
    with pytest.raises(InvalidInput) as e:
        check_supported(cpm_scene(), "builtin")
    msg = str(e.value)
    assert "materials[1]" in msg and "'CpmMat'" in msg and "builtin" in msg and "use backend yade" in msg
    check_supported(cpm_scene(), "yade")                  # every MATERIAL_TYPES entry is YADE's
    assert "CpmMat" not in BACKEND_MATERIALS["builtin"]
    with pytest.raises(InvalidInput, match="unknown backend 'lammps'"):
        check_supported(cpm_scene(), "lammps")


def test_builtin_engine_refuses_cpm():
    from apps.dem_app.engine import BuiltinBackend
    with pytest.raises(InvalidInput, match="CpmMat"):
        BuiltinBackend(cpm_scene())
