"""Doctest collection (pyproject: --doctest-modules over mupif_lite/, workflows/, apps/, tests/): modules that
cannot be imported in the test interpreter are left out here, each with the reason."""

collect_ignore = [
    "apps/dem_app/yade_backend/bench_deposit_raw.py",   # a raw YADE script: imports yade, runs only under it
]
