"""OOFEM deck records outside the domain: the analysis record and the export modules.

Export modules only write results; they never change the solution. ``vtk`` / ``vtkxml`` set how often the
app's VTU series is written (``tstep_all`` / ``tstep_step k``), ``errorcheck`` selects how the check block is
read (:mod:`.checks`); every other output module OOFEM knows is accepted with a one-line notice that it is
not written. An unknown module name is refused (it may be a typo), with the names that are accepted.
"""
from __future__ import annotations

from .oofem_lexer import Record
from .problem import Analysis, Material

ANALYSIS_RECORDS = ("linearstatic", "staticstructural", "nonlinearstatic", "deidynamic")
WRITTEN_MODULES = ("vtk", "vtkxml", "errorcheck")
OUTPUT_ONLY_MODULES = ("vtkxmlxfem", "vtkxmlperiodic", "vtkxmllattice", "vtkhdf5", "vtkmemory", "hom", "matlab",
                       "elementmatlab", "gpexportmodule", "poiexportmodule", "dofmanexportmodule", "dm", "progress",
                       "solutionstatus", "crackvectorexport")


def expect(rec: Record, allowed: tuple[str, ...] | dict, group: str) -> None:
    if rec.keyword not in allowed:
        raise rec.error(f"not supported as {group}; supported: {', '.join(allowed)}")


def read_module(mod: Record, notices: list[str]) -> int | None:
    """Read one export-module record; returns the VTU output interval it asks for (None: no change)."""
    expect(mod, WRITTEN_MODULES + OUTPUT_ONLY_MODULES, "export module")
    if mod.keyword in OUTPUT_ONLY_MODULES:
        mod.used.update(range(1, len(mod.tokens)))
        notices.append(f"{mod.where()}: output module not written by this app (it does not change the solution): ignored")
        return None
    if mod.keyword == "errorcheck":
        mod.real("tolerance", None)
        return None
    every = 1 if mod.has("tstep_all") else mod.int("tstep_step", 1)
    for name in ("tstep_all", "domain_all"):
        mod._find(name)
    for name in ("vars", "primvars", "cellvars", "domain_mask", "regionstoskip"):
        mod.int_array(name, None)
    mod.int("stype", 0)
    mod.range_list("tsteps_out")
    return every


def analysis_from_record(rec: Record, materials: dict[int, Material], warnings: list[str]) -> Analysis:
    kw = rec.keyword
    nsteps = rec.int("nsteps")
    for name in ("lstype", "smtype", "renumber", "nmodules", "nmsteps"):
        rec.int(name, None)
    external = any(m.kind == "external" for m in materials.values())
    if kw == "linearstatic":
        if external:
            raise rec.error("LinearStatic cannot use MultiScaleSMMat materials; use NonLinearStatic")
        return Analysis("linear_static", nsteps, 1.0, oofem_record=kw)
    if kw == "staticstructural":
        dt = rec.real("deltat", 1.0)
        rtol = rec.real("rtolv", rec.real("rtolf", 1e-6))
        return Analysis("nonlinear_static" if external else "linear_static", nsteps, dt, rtol=rtol,
                        max_iter=rec.int("maxiter", 30), oofem_record=kw)
    if kw == "nonlinearstatic":
        mode = rec.int("controlmode", None)
        if mode is None:
            mode = rec.int("controllmode", 0)
        if mode == 0:
            for name in ("psi", "steplength", "initialsteplength"):
                rec.real(name, None)
            for name in ("hpc", "hpcw"):
                rec.real_array(name, None)
            warnings.append(f"{rec.where()}: controlmode 0 (indirect, arc-length) is not supported: "
                            f"solved with direct load / displacement control (controlmode 1)")
        stiff = rec.int("stiffmode", 0)
        for name in ("refloadmode", "nonlinform", "manrmsteps"):
            rec.int(name, None)
        return Analysis("nonlinear_static", nsteps, rec.real("deltat", 1.0), rtol=rec.real("rtolv", 1e-3),
                        max_iter=rec.int("maxiter", 30), stiffness_mode="elastic" if stiff == 2 else "tangent",
                        oofem_record=kw)
    if external:
        raise rec.error("DEIDynamic cannot use MultiScaleSMMat materials")
    return Analysis("explicit", nsteps, rec.real("deltat"), damping=rec.real("dumpcoef", 0.0), oofem_record=kw)
