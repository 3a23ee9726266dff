"""Checkpoint and resume of coupled runs (issue 12, item 4).

The known answer is the uninterrupted run of the same scene: ``mupif-lite run SCENE --checkpoint-every K
--out DIR`` (apps as processes) is SIGKILLed once its first checkpoint exists, its apps must die with it
(PR_SET_PDEATHSIG) and leave no /dev/shm file once the resumed run has ended, ``--resume DIR`` finishes
it, and every number of its --json and summary.json (timings excepted) and the final VTU fields equal the
uninterrupted run's BIT FOR BIT (builtin apps). Then the refusals: a corrupted, foreign or mismatched
checkpoint, conflicting arguments, a finished run.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from resume_runs import (SURFACE_AND_CONTACT, YADE_REL, check_killed_run_resumes_bit_for_bit, cli, finish,
                         kill_after_first_checkpoint, no_shm_of)

from mupif_lite import checkpoint as ckpt
from mupif_lite.workflow import AppSet
from workflows.contact import ContactCoupling, two_bars


@pytest.mark.slow
@pytest.mark.parametrize("case", SURFACE_AND_CONTACT)
def test_killed_run_resumes_to_the_uninterrupted_result_bit_for_bit(case, tmp_path):
    """Surface and contact scenes (the volume and FE² ones: test_checkpoint_resume_volume.py)."""
    check_killed_run_resumes_bit_for_bit(case, tmp_path)


# --- refusals (in-process: a small contact run) -------------------------------------------------------
def bars_run(tmp_path: Path, monkeypatch, cells: int = 10, stop: int | None = None, **opts) -> ContactCoupling:
    """Two bars meeting (contact from step ~8), 30 steps, in-process; ``stop``: end the loop early (as a kill)."""
    monkeypatch.setattr(ckpt, "options", ckpt.RunOptions(workflow="bars", argv=["--cells", str(cells)], **opts))
    with AppSet("inprocess") as apps:
        wf = ContactCoupling(apps.get("fem"), apps.get("dem"), penalty=4e9, progress=False, out_dir=tmp_path)
        wf.initialize(fem_problem=two_bars(length=0.5, cells=cells, speed=1.0, gap=1e-5), steps=30)
        wf.run(stop)
    return wf


def test_in_process_resume_is_bitwise_and_a_mismatched_checkpoint_names_file_and_cause(tmp_path, monkeypatch):
    whole = bars_run(tmp_path / "whole", monkeypatch)
    assert max(r["contacts"] for r in whole.rows) > 0
    bars_run(tmp_path / "cut", monkeypatch, stop=12, checkpoint_every=12)
    path = tmp_path / "cut" / ckpt.CHECKPOINT_NAME
    assert ckpt.read_meta(path)["step"] == 12 and not ckpt.read_meta(path)["finished"]
    resumed = bars_run(tmp_path / "resumed", monkeypatch, resume=path)
    assert resumed.rows == whole.rows                       # python floats from both: exact
    assert np.array_equal(resumed.x, whole.x)
    with pytest.raises(ckpt.CheckpointError, match=r"checkpoint\.h5: app 'fem' refused its state: InvalidInput: "
                                                     r"fem\.setProperty\(state\): the state is not of this problem: u"):
        bars_run(tmp_path / "other", monkeypatch, cells=12, resume=path)
    bars_run(tmp_path / "full", monkeypatch, checkpoint_every=12)
    with pytest.raises(ckpt.CheckpointError, match=r"checkpoint\.h5: the run is finished \(step 30 of 30\)"):
        bars_run(tmp_path / "again", monkeypatch, resume=tmp_path / "full" / ckpt.CHECKPOINT_NAME)


def test_cli_refusals_name_the_file_and_what_is_wrong(tmp_path, capsys):
    from mupif_lite.cli import main
    run = tmp_path / "run"
    run.mkdir()
    ckpt.write(run, {"workflow": "cantilever-impact", "argv": ["--quick", "--out", str(run)], "step": 10, "steps": 20,
                     "finished": False, "checkpoint_every": 10}, {"n": 10}, {})
    assert main(["run", "cantilever-impact", "--resume", str(run), "--steps", "30"]) == 2
    err = capsys.readouterr().err
    assert "arguments that differ from the run's: --steps 30 (the run did not use it)" in err
    assert main(["run", "cantilever-impact", "--resume", str(run), "--out", "elsewhere"]) == 2
    assert f"--out elsewhere (the run used --out {run})" in capsys.readouterr().err
    assert main(["run", "demo", "--resume", str(run)]) == 2
    assert "a checkpoint of 'cantilever-impact', not of 'demo'" in capsys.readouterr().err
    data = (run / ckpt.CHECKPOINT_NAME).read_bytes()
    (run / ckpt.CHECKPOINT_NAME).write_bytes(data[: len(data) // 2])       # a torn file (not ours: we rename)
    assert main(["run", "cantilever-impact", "--resume", str(run)]) == 2
    assert f"{run / ckpt.CHECKPOINT_NAME}: not a readable mupif-lite checkpoint" in capsys.readouterr().err
    assert main(["run", "cantilever-impact", "--resume", str(tmp_path / "none")]) == 2
    assert "no checkpoint there" in capsys.readouterr().err
    assert main(["run", "cantilever-impact", "--checkpoint-every", "x"]) == 2
    assert "--checkpoint-every: expected a number of coupling steps, got 'x'" in capsys.readouterr().err


def test_workflow_attributes_round_trip_through_the_hdf5_file(tmp_path):
    """Lists of (time, array) stack into columns, nested lists of arrays and objects (an accelerator) come back."""
    from mupif_lite.io import load_checkpoint, save_checkpoint
    from workflows import checkpointing as cp
    from workflows.surface import IQNILS

    rng = np.random.default_rng(0)
    acc = IQNILS()
    acc.start()
    acc.old = [([rng.random(6), rng.random(6)], [rng.random(6), rng.random(6)])]
    stages = [(0.1 * k, rng.random((4, 3))) for k in range(5)]
    saved = {"stages": cp._saved(stages), "acc": cp._saved(acc), "hist": cp._saved([rng.random(3)] * 3)}
    assert set(saved["stages"]) == {cp.STACKED, "tuples"}
    save_checkpoint(tmp_path / "c.h5", saved)
    back = load_checkpoint(tmp_path / "c.h5")
    got = cp._restored(None, back["stages"])
    assert [t for t, _ in got] == [t for t, _ in stages] and all(np.array_equal(a, b) for (_, a), (_, b) in zip(got, stages))
    fresh = IQNILS()
    fresh.start()
    cp._restored(fresh, back["acc"])
    assert all(np.array_equal(a, b) for a, b in zip(fresh.old[0][0], acc.old[0][0])) and fresh.prev is None
    assert isinstance(fresh.old[0][0], list)
    assert len(cp._restored(None, back["hist"])) == 3


@pytest.mark.slow
def test_killed_yade_demo_resumes_to_the_uninterrupted_result_within_round_off(tmp_path):
    """The demo on YADE (its DEM app re-execs under the YADE python), 300 spheres in two layers: resumed
    against uninterrupted. YADE's re-inserted interactions sum forces in another order
    (tests/dem/test_yade_state.py), so the runs agree to round-off grown over the remaining steps, not bit
    for bit. The growth depends on the flow: resumed at step 100 (spheres still falling onto each other)
    the rows differed by up to 12 % (measured; the deposition's own chaos, as between the two backends);
    resumed at step 900 of 1000 (the bed at rest, the case checked here) see YADE_REL."""
    from apps.dem_app.yade_backend.env import yade_missing_reason
    if yade_missing_reason():
        pytest.skip(f"YADE not installed: {yade_missing_reason()}")
    # 1000 steps: at 600 the bed may still carry 2.35 % of its weight in motion (this CPU's packing; the demo's 2 %
    # check then fails before any resume), at 1000 it is at rest (0.52 %)
    args = ["--dem-backend", "yade", "--spheres", "300", "--steps", "1000", "--report-every", "100"]
    killed, reference = tmp_path / "killed", tmp_path / "reference"
    finish(cli("demo", *args, "--out", str(reference)))
    first = kill_after_first_checkpoint(["demo", *args, "--checkpoint-every", "900", "--out", str(killed)], killed)
    assert first["meta"]["step"] == 900
    finish(cli("demo", "--resume", str(killed)))
    ra, rb = (json.loads((d / "summary.json").read_text())["rows"] for d in (killed, reference))
    assert [r["step"] for r in ra] == [r["step"] for r in rb] == list(range(100, 1001, 100))
    assert ra[:9] == rb[:9]                                        # up to the checkpoint: the first run's rows
    worst = max(abs(ra[-1][k] / rb[-1][k] - 1) for k in ("surface_force_ratio", "reaction_ratio", "max_deflection"))
    print(f"YADE demo resumed at 900 vs uninterrupted, step 1000: largest relative difference {worst:.3g}")
    assert worst < YADE_REL
    assert not no_shm_of(first["pids"])
