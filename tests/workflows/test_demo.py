"""The demo surface coupling as real processes over Zenoh: the force the DEM spheres put on the FEM
surface equals their weight once at rest (within 2 %: side walls hold ~1 % by friction), and the FEM
base reaction balances the applied interface force to round-off (1e-9 W)."""
from workflows.demo import run


def test_demo_spheres_on_fem_block_carry_their_weight(tmp_path):
    row = run(n_spheres=200, steps=300, substeps=10, mode="process", out_dir=str(tmp_path), report_every=100)
    assert abs(row["surface_force_ratio_tail"] - 1.0) < 0.02
    assert abs(row["reaction_ratio"] - row["surface_force_ratio"]) < 1e-9
    assert row["kinetic_energy"] < 1e-4
    assert list(tmp_path.glob("*.log")), "each app logs to the run folder"
