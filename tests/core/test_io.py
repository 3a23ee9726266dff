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


def test_pvd_series_indexes_every_vtu(tmp_path):
    series = PvdSeries(tmp_path, "block")
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    for k in range(3):
        series.write(0.5 * k, pts, [("tetra", np.array([[0, 1, 2, 3]]))], point_data={"u": pts * k})
    entries = ET.parse(series.pvd_path).getroot().findall("./Collection/DataSet")
    assert [float(e.get("timestep")) for e in entries] == [0.0, 0.5, 1.0]
    last = meshio.read(tmp_path / entries[-1].get("file"))
    np.testing.assert_allclose(last.point_data["u"], pts * 2)
