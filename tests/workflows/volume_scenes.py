"""The patch-test block of the volume-coupling tests lives in workflows/scenes/volume_patch.py (the Arlequin
penalty sweep uses it too)."""
from workflows.scenes.volume_patch import (ARLEQUIN_REGION, ARLEQUIN_ZONE, E, L, N_EL, R, REGION,  # noqa: F401
                                           arlequin_scene, exact, patch_problem, patch_scene)
