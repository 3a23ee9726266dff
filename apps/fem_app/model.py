"""The discretised problem: geometry, operators and load vectors built (lazily) from a :class:`Problem`.

Gauss-point arrays concatenate the blocks in order, each cell-major (row = cell * n_gauss + q within a
block), which is the :class:`mupif_lite.Field` ``gauss`` layout when the mesh has a single block.
"""
from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp

from mupif_lite.errors import InvalidInput

from . import assembly
from .problem import Problem, boundary_faces, face_nodes


class FemModel:
    def __init__(self, problem: Problem):
        self.problem = problem
        self.n_nodes = problem.n_nodes
        self.n_dofs = 3 * self.n_nodes
        self.geoms = [assembly.block_geometry(problem.points, b.conn, b.etype, b.labels) for b in problem.blocks]
        self._load_cache: tuple[tuple[float, ...], np.ndarray] | None = None
        self.gp_offsets = np.cumsum([0] + [g.wdet.size for g in self.geoms])
        self.n_gauss_total = int(self.gp_offsets[-1])
        self._elastic_d, self._density = [], []
        for b in problem.blocks:  # per material, then indexed per element (no per-element Python work)
            keys = list(dict.fromkeys(b.material.tolist()))
            where = {k: i for i, k in enumerate(keys)}
            index = np.fromiter((where[k] for k in b.material.tolist()), np.int64, len(b.material))
            self._elastic_d.append(np.stack([problem.materials[k].stiffness() for k in keys])[index])
            self._density.append(np.array([problem.materials[k].density for k in keys], float)[index])

    # ---- operators ----------------------------------------------------------------------------------
    @cached_property
    def stiffness(self) -> sp.csr_matrix:
        """The elastic stiffness K (all DOFs)."""
        return self.assemble(None)

    @cached_property
    def pattern(self) -> assembly.NodePattern:
        return assembly.NodePattern([g.conn for g in self.geoms], self.n_nodes)

    def assemble(self, gauss_tangent: np.ndarray | None) -> sp.csr_matrix:
        """K from a per-Gauss-point 6x6 tangent (n_gauss_total, 6, 6), or the elastic one when None."""
        local = []
        for i, g in enumerate(self.geoms):
            if gauss_tangent is None:
                d = self._elastic_d[i]
                local.append(assembly.element_stiffness_isotropic(g, d[:, 0, 1], d[:, 3, 3]))
            else:
                d = gauss_tangent[self.gp_offsets[i]:self.gp_offsets[i + 1]].reshape(g.wdet.shape + (6, 6))
                local.append(assembly.element_stiffness(g, d))
        return self.pattern.assemble(local)

    @cached_property
    def lumped_mass(self) -> np.ndarray:
        """Diagonal (HRZ) mass per DOF, (3 n_nodes,)."""
        m = np.zeros(self.n_nodes)
        for b, rho in zip(self.problem.blocks, self._density):
            per_node = assembly.lumped_mass(self.problem.points, b.conn, b.etype, rho)
            m += np.bincount(b.conn.ravel(), weights=per_node.ravel(), minlength=self.n_nodes)
        return np.repeat(m, 3)

    @cached_property
    def elastic_gauss_tangent(self) -> np.ndarray:
        return np.concatenate([np.repeat(d, g.wdet.shape[1], axis=0) for d, g in zip(self._elastic_d, self.geoms)])

    # ---- loads --------------------------------------------------------------------------------------
    @cached_property
    def load_vectors(self) -> dict[Any, np.ndarray]:
        """Reference load vector per time-function key; f(t) = sum_k f_k(t) * vec_k."""
        pb = self.problem
        out: dict[Any, np.ndarray] = {}

        def add(key: Any, vec: np.ndarray) -> None:
            out[key] = out.get(key, 0.0) + vec

        for ld in pb.nodal_loads:
            vec = np.zeros((self.n_nodes, 3))
            np.add.at(vec, ld.nodes, ld.force)
            add(ld.function, vec.ravel())
        for ld in pb.body_loads:
            vec = np.zeros(self.n_dofs)
            for bi, elems in ld.elements:
                g = self.geoms[bi]
                sub = g.subset(elems)
                f = assembly.body_force(sub, self._density[bi][elems], ld.acceleration)
                vec += assembly.scatter_vector(sub.conn, f, self.n_nodes)
            add(ld.function, vec)
        for ld in pb.surface_loads:
            vec = np.zeros(self.n_dofs)
            for bi, elems, faces in ld.faces:
                b = pb.blocks[bi]
                fn = face_nodes(b, elems, faces)
                f = assembly.surface_force(pb.points, fn, b.etype.face_type, ld.traction)
                vec += assembly.scatter_vector(fn, f, self.n_nodes)
            add(ld.function, vec)
        return out

    def load(self, t: float) -> np.ndarray:
        """f(t) (read-only): rebuilt only when a time function's value changed since the last call (an explicit
        run with constant loads asks for it every step and in every energy)."""
        values = tuple(self.problem.function_value(key, t) for key in self.load_vectors)
        cached = self._load_cache
        if cached is not None and cached[0] == values:
            return cached[1]
        f = np.zeros(self.n_dofs)
        for value, vec in zip(values, self.load_vectors.values()):
            f += value * vec
        f.flags.writeable = False
        self._load_cache = (values, f)
        return f

    @cached_property
    def _prescribed(self) -> tuple[np.ndarray, list[tuple[Any, np.ndarray, np.ndarray]]]:
        """Fixed DOFs of the problem and, per time function, (positions in fixed, values)."""
        owner: dict[int, tuple[Any, float]] = {}
        for bc in self.problem.dirichlet:
            for n in np.asarray(bc.nodes).ravel():
                owner[3 * int(n) + bc.dof] = (bc.function, bc.value)  # the last definition wins
        fixed = np.array(sorted(owner), dtype=np.int64)
        groups: dict[Any, tuple[list[int], list[float]]] = {}
        for pos, dof in enumerate(fixed):
            fn, val = owner[int(dof)]
            groups.setdefault(fn, ([], []))
            groups[fn][0].append(pos)
            groups[fn][1].append(val)
        return fixed, [(k, np.array(p), np.array(v)) for k, (p, v) in groups.items()]

    @property
    def fixed_dofs(self) -> np.ndarray:
        return self._prescribed[0]

    def prescribed_values(self, t: float) -> np.ndarray:
        fixed, groups = self._prescribed
        out = np.zeros(len(fixed))
        for key, pos, vals in groups:
            out[pos] = vals * self.problem.function_value(key, t)
        return out

    @property
    def has_time_varying_prescribed(self) -> bool:
        return any(np.any(vals != 0.0) for _, _, vals in self._prescribed[1])

    # ---- Gauss-point quantities ---------------------------------------------------------------------
    def gauss_strain(self, u: np.ndarray) -> np.ndarray:
        return np.concatenate([assembly.gauss_strain(g, u).reshape(-1, 6) for g in self.geoms])

    def elastic_stress(self, strain: np.ndarray) -> np.ndarray:
        out = np.empty_like(strain)
        for i, g in enumerate(self.geoms):
            sl = slice(self.gp_offsets[i], self.gp_offsets[i + 1])
            eps = strain[sl].reshape(g.wdet.shape + (6,))
            out[sl] = np.einsum("eij,eqj->eqi", self._elastic_d[i], eps).reshape(-1, 6)
        return out

    def internal_force(self, stress: np.ndarray) -> np.ndarray:
        f = np.zeros(self.n_dofs)
        for i, g in enumerate(self.geoms):
            s = stress[self.gp_offsets[i]:self.gp_offsets[i + 1]].reshape(g.wdet.shape + (6,))
            f += assembly.scatter_vector(g.conn, assembly.internal_force(g, s), self.n_nodes)
        return f

    def internal_force_at(self, nodes: np.ndarray, u: np.ndarray, stress_rows: np.ndarray,
                          stress_values: np.ndarray) -> np.ndarray:
        """The internal force of :meth:`internal_force` (elastic stress of ``u``, the Gauss rows ``stress_rows``
        replaced by ``stress_values``) exact at the DOFs of ``nodes`` only (elsewhere partial): only the
        elements touching them are evaluated, each as in the full sum and scattered in the same order (a
        reaction needs a few supports, not the whole mesh)."""
        f = np.zeros(self.n_dofs)
        replaced = np.zeros(self.n_gauss_total, bool)
        replaced[stress_rows] = True
        full = np.zeros((self.n_gauss_total, 6))
        full[stress_rows] = stress_values
        for i, g in enumerate(self.geoms):
            elems = np.flatnonzero(np.isin(g.conn, nodes).any(axis=1))
            if not len(elems):
                continue
            sub = g.subset(elems)
            nq = g.wdet.shape[1]
            eps = assembly.gauss_strain(sub, u)
            s = np.einsum("eij,eqj->eqi", self._elastic_d[i][elems], eps)
            rows = (self.gp_offsets[i] + elems[:, None] * nq + np.arange(nq)).ravel()
            s = s.reshape(-1, 6)
            s[replaced[rows]] = full[rows[replaced[rows]]]
            f += assembly.scatter_vector(sub.conn, assembly.internal_force(sub, s.reshape(len(elems), nq, 6)),
                                         self.n_nodes)
        return f

    @cached_property
    def gauss_positions(self) -> np.ndarray:
        return np.concatenate([g.gauss_xyz.reshape(-1, 3) for g in self.geoms])

    @cached_property
    def gauss_weights(self) -> np.ndarray:
        """|det J| w of every Gauss point (volume weights)."""
        return np.concatenate([g.wdet.ravel() for g in self.geoms])

    def nodal_average(self, gauss_values: np.ndarray) -> np.ndarray:
        """Volume-weighted average of element means at the nodes (OOFEM stype 0)."""
        ncomp = gauss_values.shape[1]
        acc, wsum = np.zeros((self.n_nodes, ncomp)), np.zeros(self.n_nodes)
        for i, g in enumerate(self.geoms):
            vals = gauss_values[self.gp_offsets[i]:self.gp_offsets[i + 1]].reshape(g.wdet.shape + (ncomp,))
            vol = g.wdet.sum(axis=1)
            mean = np.einsum("eq,eqc->ec", g.wdet, vals) / vol[:, None]
            nn = g.conn.shape[1]
            w = np.repeat(vol, nn)
            wsum += np.bincount(g.conn.ravel(), weights=w, minlength=self.n_nodes)
            for c in range(ncomp):
                acc[:, c] += np.bincount(g.conn.ravel(), weights=w * np.repeat(mean[:, c], nn), minlength=self.n_nodes)
        return acc / np.maximum(wsum, 1e-300)[:, None]

    def gauss_row(self, element_label: int, gp: int) -> int:
        """Row of OOFEM's element ``number`` / ``gp`` (1-based) in the Gauss arrays."""
        bi, e = self.problem.element_index(element_label)
        nq = self.geoms[bi].wdet.shape[1]
        if not 1 <= gp <= nq:
            raise InvalidInput(f"element {element_label}: gp {gp} outside 1..{nq}")
        return int(self.gp_offsets[bi] + e * nq + gp - 1)

    @cached_property
    def boundary(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        return boundary_faces(self.problem)
