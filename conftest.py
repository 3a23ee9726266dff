"""Doctest collection (pyproject: --doctest-modules over mupif_lite/, workflows/, apps/, tests/): modules that
must not be imported in the test interpreter are left out here, each with the reason."""

collect_ignore = [
    # run only under the YADE python; the tests check that the test process never imports them
    "apps/dem_app/yade_backend/bench_deposit_raw.py",   # a raw YADE script: imports yade at the top
    "apps/dem_app/yade_backend/backend.py",
    "apps/dem_app/yade_backend/_yade.py",
]
