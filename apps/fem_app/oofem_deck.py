"""Reader of OOFEM text input (2013 and current syntax) into a :class:`Problem`.

Lexical rules as OOFEM's reader (see shared/oofem/OOFEM_FORMAT.md): one record per line, ``#`` lines are
comments, a trailing ``\\`` continues the line, ``@include "file"`` inserts a file, everything outside
double quotes is lower-cased, an attribute is the first token equal to its name. Records and attributes
this reader does not support are refused with the line number and the record name; a malformed value
with what was expected. Tokens never read give a warning (OOFEM's "Unread token(s)").
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from mupif_lite.errors import InvalidInput

from .elements import HEX8, HEX8_BBAR, HEX20, TET4, TET10
from .oofem_lexer import Record, logical_lines, tokenize
from .oofem_records import ANALYSIS_RECORDS, analysis_from_record, expect as _expect, read_module
from .problem import (Block, BodyLoad, ConstantFunction, Dirichlet, HeavisideFunction, Material,
                      NodalLoad, PeakFunction, PiecewiseLinearFunction, Problem, SurfaceLoad)

ELEMENT_RECORDS = {"lspace": HEX8, "lspacebb": HEX8_BBAR, "qspace": HEX20, "ltrspace": TET4, "qtrspace": TET10}
MATERIAL_RECORDS = ("isole", "multiscalesmmat")
BC_RECORDS = ("boundarycondition", "nodalload", "deadweight", "constantsurfaceload")
FUNCTION_RECORDS = ("constantfunction", "piecewiselinfunction", "heavisideltf", "peakfunction")


# ---- the deck ---------------------------------------------------------------------------------------
@dataclass
class Deck:
    problem: Problem
    output_file: str
    description: str
    analysis_record: str
    modules: list[str]
    checker: str          # "errorcheck" (current decks) or "extractor" (2013 decks without the module)
    source: str
    text: str


class _Reader:
    def __init__(self, text: str, source: str, base_dir: str):
        self.source = source
        self.lines = logical_lines(text, source, base_dir)
        self.pos = 0
        self.warnings: list[str] = []
        self.notices: list[str] = []

    def raw(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.lines):
            raise InvalidInput(f"{self.source}: the deck ends where {what} was expected")
        line, no, _ = self.lines[self.pos]
        self.pos += 1
        return line.strip(), no

    def record(self, what: str) -> Record:
        if self.pos >= len(self.lines):
            raise InvalidInput(f"{self.source}: the deck ends where {what} was expected")
        line, no, src = self.lines[self.pos]
        self.pos += 1
        return Record(tokenize(line), no, src)

    def peek_keyword(self) -> str | None:
        if self.pos >= len(self.lines):
            return None
        toks = tokenize(self.lines[self.pos][0])
        return toks[0] if toks else None

    def done(self, rec: Record) -> None:
        left = rec.unread()
        if left:
            self.warnings.append(f"{rec.where()}: unread token(s) {' '.join(left)}")


def parse_deck(text: str, source: str = "<deck>", base_dir: str | None = None) -> Deck:
    """Parse an OOFEM deck given as text; ``base_dir`` resolves ``@include`` (default: the cwd)."""
    rd = _Reader(text, source, base_dir or os.getcwd())
    output_file, _ = rd.raw("the output file name")
    description, _ = rd.raw("the job description")

    an_rec = rd.record("the analysis record")
    _expect(an_rec, ANALYSIS_RECORDS, "analysis record")
    if an_rec.int("nmsteps", 0):
        raise an_rec.error("metasteps (nmsteps) are not supported")
    modules, output_every = [], 0
    for _ in range(an_rec.int("nmodules", 0)):
        mod = rd.record("an export module record")
        every = read_module(mod, rd.notices)
        if every is not None:
            output_every = every
        modules.append(mod.keyword)
        rd.done(mod)

    dom = rd.record("the domain record")
    if dom.keyword != "domain":
        raise dom.error("expected 'domain 3d'")
    if len(dom.tokens) < 2 or dom.tokens[1] != "3d":
        raise dom.error(f"domain type {dom.tokens[1:2]} is not supported; only '3d'")
    dom.used.add(1)
    rd.done(dom)

    om = rd.record("the OutputManager record")
    if om.keyword != "outputmanager":
        raise om.error("expected the OutputManager record")
    om.used.update(range(1, len(om.tokens)))  # it filters the .out file only: nothing to read

    size = rd.record("the size record (ndofman ... nltf ...)")
    if size.keyword != "ndofman":
        raise size.error("expected the size record 'ndofman N nelem E ncrosssect C nmat M nbc B nic I nltf F [nset S]'")
    size.used.add(0)
    n_nodes = size._int(1, "ndofman")
    counts = {k: size.int(k) for k in ("nelem", "ncrosssect", "nmat", "nbc", "nic", "nltf")}
    counts["nset"] = size.int("nset", 0)
    for k in ("nbarrier", "ncontactsurf"):
        if size.int(k, 0):
            raise size.error(f"'{k}' records are not supported")
    rd.done(size)

    nodes = [rd.record(f"node record {i + 1} of {n_nodes}") for i in range(n_nodes)]
    elems = [rd.record(f"element record {i + 1} of {counts['nelem']}") for i in range(counts["nelem"])]
    sets: list[Record] = []
    if counts["nset"] and rd.peek_keyword() == "set":
        sets = [rd.record(f"set record {i + 1} of {counts['nset']}") for i in range(counts["nset"])]
    css = [rd.record("a cross-section record") for _ in range(counts["ncrosssect"])]
    mats = [rd.record("a material record") for _ in range(counts["nmat"])]
    bcs = [rd.record("a boundary condition / load record") for _ in range(counts["nbc"])]
    ics = [rd.record("an initial condition record") for _ in range(counts["nic"])]
    ltfs = [rd.record("a time function record") for _ in range(counts["nltf"])]
    if counts["nset"] and not sets:
        sets = [rd.record(f"set record {i + 1} of {counts['nset']}") for i in range(counts["nset"])]
    if rd.pos < len(rd.lines):
        extra = rd.record("nothing")
        raise extra.error("more records than the size record announces")
    for ic in ics:
        raise ic.error("initial conditions are not supported")

    builder = _Builder(rd, source)
    problem = builder.build(an_rec, nodes, elems, sets, css, mats, bcs, ltfs)
    problem.output_every = output_every
    problem.title = description
    problem.notices = rd.notices
    checker = "errorcheck" if "errorcheck" in modules else "extractor"
    return Deck(problem, output_file, description, an_rec.keyword, modules, checker, source, text)


def read_deck(path: str) -> Deck:
    try:
        with open(path) as fh:
            text = fh.read()
    except OSError as exc:
        raise InvalidInput(f"cannot read deck {path!r}: {exc}") from exc
    return parse_deck(text, source=path, base_dir=os.path.dirname(os.path.abspath(path)))


class _Builder:
    def __init__(self, rd: _Reader, source: str):
        self.rd = rd
        self.source = source

    def _by_id(self, records: list[Record], group: str) -> dict[int, Record]:
        out = {}
        for r in records:
            rid = r.record_id()
            if rid in out:
                raise r.error(f"{group} id {rid} is defined twice")
            out[rid] = r
        return out

    def build(self, an_rec, nodes, elems, sets, css, mats, bcs, ltfs) -> Problem:
        rd = self.rd
        # time functions
        functions: dict[int, Any] = {}
        for rec in ltfs:
            _expect(rec, FUNCTION_RECORDS, "time function")
            fid = rec.record_id()
            if rec.keyword == "constantfunction":
                functions[fid] = ConstantFunction(rec.real("f(t)"))
            elif rec.keyword == "piecewiselinfunction":
                if rec.has("datafile"):
                    raise rec.error("'datafile' is not supported; give 't n ... f(t) n ...'")
                rec.int("npoints", None)
                t, f = rec.real_array("t"), rec.real_array("f(t)")
                if len(t) != len(f) or not len(t):
                    raise rec.error(f"'t' and 'f(t)' must have the same non-zero size, got {len(t)} and {len(f)}")
                try:
                    functions[fid] = PiecewiseLinearFunction(t, f, oofem_before_first=True, warnings=rd.warnings)
                except InvalidInput as exc:
                    raise rec.error(str(exc)) from None
            elif rec.keyword == "heavisideltf":
                functions[fid] = HeavisideFunction(rec.real("origin"), rec.real("value"))
            else:
                functions[fid] = PeakFunction(rec.real("t"), rec.real("f(t)"))
            rd.done(rec)

        # nodes
        node_ids, coords, node_recs = [], [], {}
        for rec in nodes:
            if rec.keyword != "node":
                raise rec.error("not supported as a DOF manager; supported: node")
            nid = rec.record_id()
            if nid in node_recs:
                raise rec.error(f"node {nid} is defined twice")
            c = rec.real_array("coords")
            if len(c) != 3:
                raise rec.error(f"'coords' must have 3 values in domain 3d, got {len(c)}")
            for bad in ("dofidmask", "lcs", "ic", "doftype", "mastermask"):
                if rec.has(bad):
                    raise rec.error(f"attribute '{bad}' is not supported")
            node_ids.append(nid)
            coords.append(c)
            node_recs[nid] = rec
        labels = np.array(node_ids, dtype=np.int64)
        row_of = {nid: i for i, nid in enumerate(node_ids)}
        points = np.array(coords, float).reshape(-1, 3)

        # sets
        set_recs = self._by_id(sets, "set")
        # elements
        elem_rows: dict[str, list] = {k: [] for k in ELEMENT_RECORDS}
        elem_info: dict[int, tuple[str, int, Record]] = {}
        for rec in elems:
            _expect(rec, ELEMENT_RECORDS, "element")
            eid = rec.record_id()
            if eid in elem_info:
                raise rec.error(f"element {eid} is defined twice")
            et = ELEMENT_RECORDS[rec.keyword]
            conn = rec.int_array("nodes")
            if len(conn) != et.n_nodes:
                raise rec.error(f"'nodes' must list {et.n_nodes} nodes for {rec.keyword}, got {len(conn)}")
            missing = [n for n in conn if n not in row_of]
            if missing:
                raise rec.error(f"node(s) {missing} are not defined")
            nip = rec.int("nip", et.n_gauss)
            if nip != et.n_gauss:
                raise rec.error(f"nip {nip} is not supported for {rec.keyword}; only {et.n_gauss}")
            for bad in ("activityltf", "reducedshearint", "lcs"):
                if rec.has(bad):
                    raise rec.error(f"attribute '{bad}' is not supported")
            elem_info[eid] = (rec.keyword, len(elem_rows[rec.keyword]), rec)
            elem_rows[rec.keyword].append((eid, [row_of[n] for n in conn]))
        if not elem_info:
            raise InvalidInput(f"{self.source}: the deck has no elements")

        def set_of(rec: Record, sid: int) -> Record:
            if sid not in set_recs:
                raise rec.error(f"set {sid} is not defined")
            return set_recs[sid]

        set_cache: dict[int, dict[str, Any]] = {}

        def set_content(rec: Record, sid: int) -> dict[str, Any]:
            if sid in set_cache:
                return set_cache[sid]
            s = set_of(rec, sid)
            if s.keyword != "set":
                raise s.error("expected a Set record")
            if s.has("elementedges"):
                raise s.error("'elementedges' are not supported")
            nodes_ = list(s.int_array("nodes", np.array([], int))) + s.range_list("noderanges")
            els = list(s.int_array("elements", np.array([], int))) + s.range_list("elementranges")
            eb = s.int_array("elementboundaries", np.array([], int))
            if len(eb) % 2:
                raise s.error("'elementboundaries' must list (element surface) pairs")
            for n in nodes_:
                if n not in row_of:
                    raise s.error(f"node {n} is not defined")
            for e in list(els) + list(eb[0::2]):
                if e not in elem_info:
                    raise s.error(f"element {e} is not defined")
            content = {"nodes": [int(n) for n in nodes_], "elements": [int(e) for e in els],
                       "boundaries": [(int(a), int(b)) for a, b in zip(eb[0::2], eb[1::2])]}
            rd.done(s)
            set_cache[sid] = content
            return content

        # cross sections and materials
        materials: dict[int, Material] = {}
        for rec in mats:
            _expect(rec, MATERIAL_RECORDS, "material")
            mid = rec.record_id()
            rho = rec.real("d")
            young, nu = rec.real("e"), rec.real("n")
            rec.real("talpha", 0.0)
            kind = "external" if rec.keyword == "multiscalesmmat" else "isole"
            try:
                materials[mid] = Material(young, nu, rho, kind, mid)
            except InvalidInput as exc:
                raise rec.error(str(exc)) from None
            rd.done(rec)
        cs_material: dict[int, int | None] = {}
        element_cs: dict[int, int] = {}
        for rec in css:
            _expect(rec, ("simplecs",), "cross section")
            cid = rec.record_id()
            cs_material[cid] = rec.int("material", None)
            for name in ("thick", "width", "area", "iy", "iz", "ik", "beamshearcoeff"):
                rec.real(name, None)
            sid = rec.int("set", None)
            if sid is not None:
                for e in set_content(rec, sid)["elements"]:
                    element_cs[e] = cid
            rd.done(rec)

        blocks, block_index = [], {}
        for kw, rows in elem_rows.items():
            if not rows:
                continue
            mats_, lbls = [], []
            for eid, _ in rows:
                rec = elem_info[eid][2]
                cid = rec.int("crosssect", element_cs.get(eid))
                if cid is not None and cid not in cs_material:
                    raise rec.error(f"cross section {cid} is not defined")
                mid = cs_material.get(cid) if cid is not None else None
                if mid is None:
                    mid = rec.int("mat", None)
                if mid is None:
                    raise rec.error("no material: give 'mat m' or a SimpleCS with 'material m'")
                if mid not in materials:
                    raise rec.error(f"material {mid} is not defined")
                mats_.append(mid)
                lbls.append(eid)
            block_index[kw] = len(blocks)
            blocks.append(Block(ELEMENT_RECORDS[kw], np.array([c for _, c in rows], np.int64),
                                np.array(mats_, dtype=object), np.array(lbls, np.int64)))

        def elem_loc(e: int) -> tuple[int, int]:
            kw, idx, _ = elem_info[e]
            return block_index[kw], idx

        # boundary conditions and loads
        bc_recs = {}
        for rec in bcs:
            _expect(rec, BC_RECORDS, "boundary condition or load")
            bid = rec.record_id()
            ltf = rec.int("loadtimefunction")
            if ltf <= 0 or ltf not in functions:
                raise rec.error(f"loadtimefunction {ltf} is not a defined time function (1..{len(functions)})")
            bc_recs[bid] = rec
        problem = Problem(points, blocks, materials, functions, node_labels=labels, warnings=rd.warnings)

        def set_nodes(rec: Record, sid: int) -> np.ndarray:
            c = set_content(rec, sid)
            rows_ = [row_of[n] for n in c["nodes"]]
            for e in c["elements"]:
                bi, idx = elem_loc(e)
                rows_.extend(blocks[bi].conn[idx].tolist())
            for e, s in c["boundaries"]:
                bi, idx = elem_loc(e)
                et = blocks[bi].etype
                if not 1 <= s <= len(et.faces):
                    raise rec.error(f"element {e} has no surface {s} (1..{len(et.faces)})")
                rows_.extend(blocks[bi].conn[idx, list(et.faces[s - 1])].tolist())
            return np.unique(np.array(rows_, np.int64))

        def bc_value_for(rec: Record, dof: int) -> float:
            dofs = rec.int_array("dofs", None)
            vals = rec.real_array("values", None)
            if vals is not None:
                if dofs is not None and dof + 1 in dofs:
                    return float(vals[list(dofs).index(dof + 1)])
                if len(vals) == 1:
                    return float(vals[0])
                raise rec.error(f"no value for dof {dof + 1} in 'values'")
            v = rec.real("prescribedvalue", None)
            return rec.real("d", 0.0) if v is None else v

        surface_per_load: dict[int, list] = {}
        body_per_load: dict[int, list] = {}
        for bid, rec in bc_recs.items():
            ltf = rec.int("loadtimefunction")
            sid = rec.int("set", None)
            rec.int("valtype", None)
            rec.int("loadtype", None)
            rec.int("ndofs", None)
            rec.int("cstype", None)
            if rec.has("isimposedtimefunction"):
                raise rec.error("'isImposedTimeFunction' is not supported")
            if rec.keyword == "boundarycondition":
                if sid is not None:
                    nodes_ = set_nodes(rec, sid)
                    dofs = rec.int_array("dofs", np.array([1, 2, 3]))
                    for d in dofs:
                        if d not in (1, 2, 3):
                            raise rec.error(f"dof {d} is not one of 1, 2, 3 (u, v, w)")
                        problem.dirichlet.append(Dirichlet(nodes_, int(d) - 1, bc_value_for(rec, int(d) - 1), ltf))
                else:
                    bc_value_for(rec, 0)
            elif rec.keyword == "nodalload":
                comp = rec.real_array("components")
                if len(comp) != 3:
                    raise rec.error(f"'components' must have 3 values (u, v, w), got {len(comp)}")
                rec.int_array("dofs", None)
                if sid is not None:
                    problem.nodal_loads.append(NodalLoad(set_nodes(rec, sid), comp, ltf))
            elif rec.keyword == "deadweight":
                comp = rec.real_array("components")
                if len(comp) != 3:
                    raise rec.error(f"'components' must have 3 values (gx, gy, gz), got {len(comp)}")
                body_per_load[bid] = []
                if sid is not None:
                    body_per_load[bid].extend(set_content(rec, sid)["elements"])
            else:  # constantsurfaceload
                comp = rec.real_array("components")
                if len(comp) != 3:
                    raise rec.error(f"'components' must have 3 values (tx, ty, tz), got {len(comp)}")
                surface_per_load[bid] = []
                if sid is not None:
                    c = set_content(rec, sid)
                    if not c["boundaries"]:
                        raise rec.error(f"set {sid} has no 'elementBoundaries' to carry the surface load")
                    surface_per_load[bid].extend(c["boundaries"])

        def bc_ref(rec: Record, bid: int, kinds: tuple[str, ...], what: str) -> Record:
            if bid not in bc_recs or bc_recs[bid].keyword not in kinds:
                raise rec.error(f"{what} {bid} does not refer to a {' or '.join(kinds)} record")
            return bc_recs[bid]

        for nid, rec in node_recs.items():
            bc = rec.int_array("bc", None)
            if bc is not None:
                if len(bc) != 3:
                    raise rec.error(f"bc size mismatch: 'bc' must have 3 entries (u, v, w), got {len(bc)}")
                for d, b in enumerate(bc):
                    if b:
                        r = bc_ref(rec, int(b), ("boundarycondition",), "bc")
                        problem.dirichlet.insert(0, Dirichlet(np.array([row_of[nid]]), d, bc_value_for(r, d),
                                                              r.int("loadtimefunction")))
            for lid in rec.int_array("load", np.array([], int)):
                r = bc_ref(rec, int(lid), ("nodalload",), "load")
                problem.nodal_loads.append(NodalLoad(np.array([row_of[nid]]), r.real_array("components"),
                                                     r.int("loadtimefunction")))
            rd.done(rec)
        for eid, (kw, idx, rec) in elem_info.items():
            for lid in rec.int_array("bodyloads", np.array([], int)):
                bc_ref(rec, int(lid), ("deadweight",), "bodyloads")
                body_per_load[int(lid)].append(eid)
            bl = rec.int_array("boundaryloads", np.array([], int))
            if len(bl) % 2:
                raise rec.error("'boundaryloads' must list (load surface) pairs")
            for lid, s in zip(bl[0::2], bl[1::2]):
                bc_ref(rec, int(lid), ("constantsurfaceload",), "boundaryloads")
                surface_per_load[int(lid)].append((eid, int(s)))
            rd.done(rec)

        for bid, els in body_per_load.items():
            rec = bc_recs[bid]
            per_block: dict[int, list[int]] = {}
            for e in els:
                bi, idx = elem_loc(e)
                per_block.setdefault(bi, []).append(idx)
            for bi, idxs in per_block.items():
                dens = {materials[m].density for m in blocks[bi].material[idxs]}
                if 0.0 in dens:
                    rd.warnings.append(f"{rec.where()}: material density d = 0 on loaded elements: this dead "
                                       f"weight gives no load there (OOFEM's behaviour)")
            problem.body_loads.append(BodyLoad([(bi, np.array(i, np.int64)) for bi, i in per_block.items()],
                                               rec.real_array("components"), rec.int("loadtimefunction")))
        for bid, bnds in surface_per_load.items():
            rec = bc_recs[bid]
            per_block = {}
            for e, s in bnds:
                bi, idx = elem_loc(e)
                if not 1 <= s <= len(blocks[bi].etype.faces):
                    raise rec.error(f"element {e} has no surface {s} (1..{len(blocks[bi].etype.faces)})")
                per_block.setdefault(bi, []).append((idx, s - 1))
            faces = [(bi, np.array([a for a, _ in v], np.int64), np.array([b for _, b in v], np.int64))
                     for bi, v in per_block.items()]
            problem.surface_loads.append(SurfaceLoad(faces, rec.real_array("components"), rec.int("loadtimefunction")))
        for rec in bc_recs.values():
            rd.done(rec)

        problem.analysis = analysis_from_record(an_rec, materials, rd.warnings)
        rd.done(an_rec)
        if problem.analysis.kind == "explicit":
            for mid, m in materials.items():
                if m.density == 0.0:
                    rd.warnings.append(f"material {mid}: density d = 0 means zero mass: explicit dynamics cannot run")
        problem.node_sets = {sid: set_nodes(set_recs[sid], sid) for sid in set_recs}
        return problem
