"""Checkpoint and resume of the volume and FE² scenes: killed after the first checkpoint, resumed, bit for bit
the uninterrupted run (the method and the scenes' arguments: resume_runs.py; the surface and contact scenes
and the refusals: test_checkpoint_resume.py)."""
from __future__ import annotations

import pytest
from resume_runs import VOLUME_AND_FE2, check_killed_run_resumes_bit_for_bit


@pytest.mark.slow
@pytest.mark.parametrize("case", VOLUME_AND_FE2)
def test_killed_run_resumes_to_the_uninterrupted_result_bit_for_bit(case, tmp_path):
    check_killed_run_resumes_bit_for_bit(case, tmp_path)
