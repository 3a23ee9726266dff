"""A workflow's ``state_attrs`` at a checkpoint and on a resume: a listed attribute the workflow does not have is
a clear error (workflow, attribute, the class that lists it, what was expected), not a silent skip; the rows so far
and the previous checkpoint survive it; ``optional_state_attrs`` may be absent. Apps: none (the workflow's own state)."""
from __future__ import annotations

import json

import pytest

from mupif_lite import checkpoint as ckpt
from workflows.base import Workflow


class Tally(Workflow):
    """Sums the step numbers; ``peak`` exists from step 3 on (optional); ``window`` is dropped at ``forget_at``."""

    app_name = "tally"
    state_attrs = ("total", "window", "peak")
    optional_state_attrs = ("peak",)

    def _setup(self, forget_at: int = 0) -> None:
        self.total, self.window, self.forget_at = 0, [0.0], forget_at

    def coupling_step(self, n: int) -> dict:
        self.total += n
        if n >= 3:
            self.peak = n
        if n == self.forget_at:
            del self.window
        return {"step": n, "total": self.total}


class Typo(Tally):
    state_attrs = ("totl",)


class Grown(Tally):
    state_attrs = ("extra",)     # a later version of the workflow keeps one more attribute
    extra = 0


def run(cls, out, monkeypatch, steps: int = 6, stop: int | None = None, **opts) -> Workflow:
    monkeypatch.setattr(ckpt, "options", ckpt.RunOptions(workflow="tally", **opts))
    wf = cls({}, out_dir=out, progress=False)
    wf.initialize(steps=steps)
    wf.run(stop)
    return wf


def test_a_missing_state_attribute_names_workflow_attribute_and_class_and_keeps_the_rows(tmp_path, monkeypatch):
    with pytest.raises(ckpt.CheckpointError, match=r"tally: no checkpoint written at coupling step 2: the workflow "
                                                   r"has no attribute 'totl' \(state_attrs of Typo\); expected every "
                                                   r"name in state_attrs to be set by _setup or the steps"):
        run(Typo, tmp_path, monkeypatch, checkpoint_every=2)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [r["total"] for r in summary["rows"]] == [1, 3] and "'totl'" in summary["metrics"]["failure"]
    assert not (tmp_path / ckpt.CHECKPOINT_NAME).exists()


def test_an_attribute_gone_later_keeps_the_previous_checkpoint_which_resumes_to_the_whole_run(tmp_path, monkeypatch):
    whole = run(Tally, tmp_path / "whole", monkeypatch)
    monkeypatch.setattr(ckpt, "options", ckpt.RunOptions(workflow="tally", checkpoint_every=2))
    wf = Tally({}, out_dir=tmp_path / "cut", progress=False)
    wf.initialize(steps=6, forget_at=3)
    with pytest.raises(ckpt.CheckpointError, match=r"at coupling step 4: the workflow has no attribute 'window' "
                                                   r"\(state_attrs of Tally\).*the previous checkpoint, if any, is kept"):
        wf.run()
    path = tmp_path / "cut" / ckpt.CHECKPOINT_NAME
    assert ckpt.read_meta(path)["step"] == 2                 # the step-2 checkpoint, untouched
    _, state = ckpt.read(path)
    assert "peak" not in state["workflow"]["attrs"]          # optional and not yet set at step 2: not saved
    resumed = run(Tally, tmp_path / "resumed", monkeypatch, resume=path)
    assert resumed.rows == whole.rows and resumed.peak == 6


def test_a_checkpoint_without_a_listed_attribute_is_refused_on_resume(tmp_path, monkeypatch):
    run(Tally, tmp_path / "old", monkeypatch, stop=2, checkpoint_every=2)
    path = tmp_path / "old" / ckpt.CHECKPOINT_NAME
    with pytest.raises(ckpt.CheckpointError, match=r"checkpoint\.h5: the checkpoint holds no state attribute "
                                                   r"\['extra'\] of tally"):
        run(Grown, tmp_path / "new", monkeypatch, resume=path)
