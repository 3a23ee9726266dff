"""VTU/PVD series and HDF5 checkpoints (exact round trip of every type a run needs to resume)."""
import xml.etree.ElementTree as ET

import meshio
import numpy as np

from mupif_lite import Field, Mesh, Property, TimeStep
from mupif_lite.io import PvdSeries, load_checkpoint, save_checkpoint


def test_checkpoint_round_trips_exactly(tmp_path):
    mesh = Mesh(np.random.rand(5, 3), [("tetra", [[0, 1, 2, 3], [1, 2, 3, 4]])])
    state = {
        "step": TimeStep(7, 0.7, 0.1, 1.0),
        "u": Field("displacement", np.random.rand(5, 3), mesh=mesh, time=0.7, meta={"mode": "add"}),
        "f": Field("external_force", np.random.rand(2, 3), indices=[1, 4], mesh=mesh),
        "energy": Property("kinetic_energy", 1.25, time=0.7),
        "tangent": Property("rve_tangent", np.random.rand(6, 6)),
        "history": [1, 2.5, "x", None, True, (np.arange(3, dtype=np.int32),)],
        "nested": {"a": {"b": np.zeros((0, 3))}},
    }
    save_checkpoint(tmp_path / "run.h5", state)
    back = load_checkpoint(tmp_path / "run.h5")
    assert back["step"] == state["step"]
    np.testing.assert_array_equal(back["u"].values, state["u"].values)
    assert back["u"].mesh.content_hash == mesh.content_hash and back["u"].meta == {"mode": "add"}
    assert back["f"].mesh is back["u"].mesh  # stored once
    np.testing.assert_array_equal(back["f"].indices, [1, 4])
    assert back["energy"].value == 1.25 and back["energy"].unit == "J"
    np.testing.assert_array_equal(back["tangent"].value, state["tangent"].value)
    assert back["history"][:5] == [1, 2.5, "x", None, True]
    assert back["history"][5][0].dtype == np.int32
    assert back["nested"]["a"]["b"].shape == (0, 3)


def _objects(path) -> int:
    import h5py
    seen = []
    with h5py.File(path, "r") as h5:
        h5.visit(seen.append)
    return len(seen)


def test_checkpoint_scalars_go_in_one_attribute_per_group_and_a_long_list_of_them_still_round_trips(tmp_path):
    """Format 2: a group's scalars and Nones are ONE JSON attribute, not a group each (the write cost is per
    object); a group whose scalars would not fit an attribute keeps format 1's group per scalar."""

    state = {"n": 12, "done": False, "name": "x", "t": np.float64(0.25), "none": None, "u": np.arange(3.0),
             "rows": [{"step": k, "f": 0.5 * k, "tag": None} for k in range(20)],
             "p": Property("kinetic_energy", 2.5), "long": list(range(12000))}       # 60 KB of JSON: above io.MAX_SCALARS_ATTR
    save_checkpoint(tmp_path / "c.h5", state)
    back = load_checkpoint(tmp_path / "c.h5")
    assert back == {**state, "u": back["u"], "p": back["p"]} and np.array_equal(back["u"], state["u"])
    assert back["p"].value == 2.5 and type(back["t"]) is float and back["done"] is False
    # state, meshes; u, rows, p, long; the 20 row dicts; long's 12000 scalar groups (too long for an attribute).
    # Format 1 had 66 groups more: the 5 scalars of state, 3 in each row dict, p's value
    assert _objects(tmp_path / "c.h5") == 2 + 4 + 20 + len(state["long"])


def test_a_format_1_checkpoint_is_still_read(tmp_path):
    """Format 1 (before scalars went into attributes): a group per scalar; cached packings and older
    checkpoints are in it."""
    import h5py
    with h5py.File(tmp_path / "old.h5", "w") as h5:
        h5.attrs.update(format="mupif-lite-checkpoint-1", meta='{"step": 3}')
        h5.create_group("meshes")
        root = h5.create_group("state")
        root.attrs["type"] = "dict"
        root.create_group("n").attrs.update(type="scalar", json="3")
        root.create_group("none").attrs["type"] = "none"
        lst = root.create_group("l")
        lst.attrs.update(type="list", length=2)
        lst.create_dataset("0", data=np.arange(2))
        lst.create_group("1").attrs.update(type="scalar", json='"x"')
        prop = root.create_group("p")
        prop.attrs.update(type="property", quantity="kinetic_energy", unit="J", time=0.0)
        prop.create_group("value").attrs.update(type="scalar", json="1.5")
    from mupif_lite.io import read_checkpoint_meta
    back = load_checkpoint(tmp_path / "old.h5")
    assert read_checkpoint_meta(tmp_path / "old.h5") == {"step": 3}
    assert list(back) == ["l", "n", "none", "p"] and back["n"] == 3 and back["none"] is None
    assert np.array_equal(back["l"][0], [0, 1]) and back["l"][1] == "x" and back["p"].value == 1.5


def test_pvd_series_indexes_every_vtu(tmp_path):
    series = PvdSeries(tmp_path, "block")
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    for k in range(3):
        series.write(0.5 * k, pts, [("tetra", np.array([[0, 1, 2, 3]]))], point_data={"u": pts * k})
    entries = ET.parse(series.pvd_path).getroot().findall("./Collection/DataSet")
    assert [float(e.get("timestep")) for e in entries] == [0.0, 0.5, 1.0]
    last = meshio.read(tmp_path / entries[-1].get("file"))
    np.testing.assert_allclose(last.point_data["u"], pts * 2)
