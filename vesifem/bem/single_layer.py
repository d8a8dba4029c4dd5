"""The Stokes single-layer operator on a vesicle surface (public entry of :mod:`vesifem.bem`).

    v(x_i) = (1/8πη) ∫_S G(x_i, y) · f(y) dS(y)

with G the Oseen tensor (free space) or Blake's tensor (no-slip wall at y = 0), f the membrane's
force density on the fluid, and x_i the collocation points: the nodes of flat P1 or curved P2
triangles (linear / quadratic density), or the limit positions of the control vertices of a Loop
surface (density Σ N_a f_a with the Loop basis).

Memory: the dense matrix has (3M) x (3N) float64 entries, 72 M N bytes (for M = N = 2562:
0.47 GB; 10242: 7.6 GB); :meth:`SingleLayer.apply` needs no matrix.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from vesifem.bem import green as greens
from vesifem.bem.elements import LAGRANGE, LOOP, lagrange_data, loop_data
from vesifem.bem.quadrature import (
    far_sources,
    pair_blocks_kernel,
    single_layer_kernel,
    tabulate,
)
from vesifem.conventions import WALL_AXIS
from vesifem.geometry.arrays import kernel_input
from vesifem.geometry.mesh import SurfaceMesh
from vesifem.geometry.reference import node_coordinates, triangle_quadrature

logger = logging.getLogger(__name__)


class WallContactError(ValueError):
    """A node lies on or below the wall (y <= 0)."""


@dataclass(frozen=True)
class BemOptions:
    """Quadrature choices (see :mod:`vesifem.bem.quadrature`).

    ``near_ratio``: "near" means closer than ``near_ratio`` element diameters to the element's
    centre; those pairs are integrated adaptively. None (the default) takes the element's own
    (:attr:`BemSurface.near_ratio`: 1.0 for flat P1 triangles, 1.5 for curved P2 and Loop
    elements). Pairs beyond ``far_ratio`` diameters use a 3-point rule of degree
    ``far_degree`` (2: on flat P1 triangles the edge midpoints, shared by neighbours,
    :attr:`BemSurface.far_shared`; elsewhere basix's interior points), the rest the 7-point
    rule; None (the default) takes the element's own (:attr:`BemSurface.far_ratio`: 3.0 for
    flat P1 triangles, 4.0 for curved P2 and Loop elements). tests/test_bem.py checks the
    resulting accuracy against refined reference integrals for targets at 1e-3 to 10 element
    sizes.
    """

    far_ratio: float | None = None
    near_ratio: float | None = None
    far_degree: int = 2
    mid_degree: int = 5
    leaf_degree: int = 5
    max_depth: int = 10
    n_duffy: int = 8
    #: radial Gauss-Legendre points of the Duffy rule on flat 3-node triangles at the wall.
    #: There the Jacobian s cancels the Oseen tensor's 1/r exactly and the basis
    #: is linear along each ray, so the free-space integrand is linear in s (one point is
    #: exact); only the wall's image part is not, smooth on the scale of the distance to the
    #: image (twice the gap to the wall): these points serve targets whose image is at least
    #: ``quadrature.FLAT_RADIAL_IMAGE_RATIO`` element diameters away, the others keep
    #: ``n_duffy``; in free space one point. None: ``n_duffy`` everywhere. Measured against 8
    #: points on the wall scene's mesh (2562 nodes, gap 0.67, every target far from its
    #: image): the applied velocity moves by 2.6e-6 relative with 2 points, 1.3e-9 with 3
    n_duffy_flat_radial: int | None = 3
    #: single-layer backend (:mod:`vesifem.bem.backends`): auto, dense, corrected or fmm
    backend: str = "dense"
    #: point-sum backends: elements within this many diameters of a target get the exact
    #: integral (the near-field correction)
    correction_ratio: float = 4.0
    #: the sparse local part used by preconditioners: elements within this many diameters
    preconditioner_ratio: float = 1.0
    #: requested relative precision of the FMM. 1e-5 (measured, 2026-12-20, 10242 nodes at
    #: the wall): the point sum to 7e-6 relative where the point sum itself is 8.5e-4 from the
    #: full quadrature, one semi-implicit step's velocity within 3.8e-6 of the one at 1e-7,
    #: the same 30 GMRES iterations, 1.9x faster (``tests/test_bem_backends.py`` asserts
    #: the FMM error below 1 % of the point sum's)
    fmm_eps: float = 1e-5
    #: the dense and the corrected backend store their matrices in single precision and
    #: apply them with double precision products and sums
    #: (:func:`vesifem.bem.point_sum.mixed_matvec`, :mod:`vesifem.bem.symmetric`): half the
    #: memory and half the time per apply, which reads the whole matrix. The rounding,
    #: 6e-8 relative per entry (the corrected backend's sparse correction stays in double
    #: precision), is 1e-2-3e-4 of the quadrature error (4e-6-2e-4 against a refined
    #: reference: ``benchmarks/output/bench_quadrature.csv``)
    single_precision: bool = True
    #: largest kernel matrix the corrected backend stores (bytes, in the precision of
    #: ``single_precision``; its symmetric half, :func:`vesifem.bem.symmetric.
    #: symmetric_entries`): 4 GiB holds it up to 15383 nodes in float32 (10242: 1.9 GB),
    #: 10858 in float64; beyond, the kernels are evaluated at every apply
    kernel_bytes_max: int = 4 * 2**30
    #: auto: dense quadrature up to this many dofs, FMM from ``auto_fmm_min`` on
    auto_dense_max: int = 3000
    auto_fmm_min: int = 20000


@dataclass
class BemSurface:
    """Topology-dependent parts of a boundary-element surface (reused when nodes move).

    Use :meth:`from_mesh` (P1/P2 Lagrange elements) or :meth:`from_loop` (Loop elements).

    ``near_ratio`` is the element's default adaptive-quadrature radius in diameters
    (:class:`BemOptions`): 1.5 for curved elements, 1.0 for flat P1 triangles, on which the
    adaptive rule is needed less far out. Measured (``benchmarks/output/bench_quadrature.csv``,
    v = 0.635 spheroids 0.1 above the wall): at 1.0 the P1 assembly takes 10-34 % less time
    and its error against a refined reference grows by 0.5-18 % of 4e-6-1.8e-4, far below the
    1e-3 discretisation error of the collocated P1 layer; on P2 (``bench_quadrature_p2.csv``)
    1.0 doubles the 1e-5 error of the sphere solutions at 2562 nodes and lowers their fitted
    order from 3.7 to 3.2, hence 1.5 there.

    ``far_ratio`` is the element's default far-rule radius in diameters: 3.0 for flat P1
    triangles, 4.0 for curved elements. Measured (the same table, "near 1.0, far 3" against
    "near 1.0, far 4"): on P1 the error against the refined reference grows from 8.6e-6 to
    1.3e-5 (oblate, 642 nodes) and from 4.5e-6 to 6.6e-6 (2562), and stays 1.8e-4 and 1.0e-4
    (prolate), still far below the discretisation error, for about half the intermediate
    rule's kernel evaluations; curved elements keep 4.0, where 3.0 and near 1.0 together cost
    P2 its order (``tests/test_bem.py``).
    """

    n_dofs: int
    sing_ptr: np.ndarray
    sing_elem: np.ndarray
    sing_uv: np.ndarray
    corners: np.ndarray
    _data_fn: Callable[[np.ndarray], tuple] = field(repr=False)
    _targets_fn: Callable[[np.ndarray], np.ndarray] = field(repr=False)
    element: int = LAGRANGE
    near_ratio: float = 1.5
    far_ratio: float = 4.0
    #: the far rule of degree 2 as points shared between elements, where the element type
    #: has one: (reference points (nq, 2), weights (nq,), (E, nq) shared point index of each
    #: element's points, number of shared points); None: the elements' own basix rule
    far_shared: tuple[np.ndarray, np.ndarray, np.ndarray, int] | None = None

    @staticmethod
    def _csr(targets: np.ndarray, elems: np.ndarray, uv: np.ndarray, n: int):
        order = np.argsort(targets, kind="stable")
        ptr = np.zeros(n + 1, dtype=np.int64)
        np.add.at(ptr, targets + 1, 1)
        return (kernel_input(np.cumsum(ptr), np.int64), kernel_input(elems[order], np.int64),
                kernel_input(uv[order]))

    @classmethod
    def from_mesh(cls, mesh: SurfaceMesh) -> BemSurface:
        tri = np.asarray(mesh.triangles, dtype=np.int64)
        order = mesh.order
        ref = node_coordinates(order)
        E, n = tri.shape
        ptr, el, uv = cls._csr(tri.ravel(), np.repeat(np.arange(E), n), np.tile(ref, (E, 1)),
                               mesh.n_points)
        far_shared = None
        if order == 1:
            # the edge-midpoint rule (degree 2, as basix's interior 3-point rule): the
            # midpoint of edge (c_k, c_k+1) is shared by the edge's two triangles, so the far
            # field costs one kernel evaluation per edge (3N) instead of three per triangle
            # (6N), and its accumulation into the matrix one third of the work
            topo = mesh.topology
            far_shared = (np.array([[0.5, 0.0], [0.5, 0.5], [0.0, 0.5]]), np.full(3, 1.0 / 6.0),
                          np.ascontiguousarray(topo.tri_edges, dtype=np.int64),
                          int(topo.edges.shape[0]))
        return cls(mesh.n_points, ptr, el, uv, tri[:, :3],
                   lambda X: lagrange_data(X, tri), lambda X: np.asarray(X, dtype=np.float64),
                   LAGRANGE, 1.0 if order == 1 else 1.5, 3.0 if order == 1 else 4.0,
                   far_shared)

    @classmethod
    def from_loop(cls, elements, limit_matrix) -> BemSurface:
        """Loop elements (:class:`vesifem.loop.patches.LoopElements`) with the (N, N) limit
        matrix L of their control mesh: density dofs are the Loop coefficients, collocation
        points the limit positions L X of the control vertices
        (:meth:`vesifem.loop.operator.LoopOperator.bem_surface` builds it)."""
        el = elements
        E = el.n_elements
        n = limit_matrix.shape[0]
        ref = node_coordinates(1)
        ptr, se, uv = cls._csr(el.corners.ravel(), np.repeat(np.arange(E), 3),
                               np.tile(ref, (E, 1)), n)
        L = limit_matrix
        return cls(n, ptr, se, uv, el.corners,
                   lambda X: loop_data(X, el), lambda X: L @ np.asarray(X, dtype=np.float64),
                   LOOP)

    def single_layer(self, points: np.ndarray, wall: bool = False, viscosity: float = 1.0,
                     options: BemOptions | None = None) -> SingleLayer:
        """The operator at node (or control) positions ``points`` (N, 3)."""
        return SingleLayer(self, np.asarray(points, dtype=np.float64), wall, viscosity,
                           options or BemOptions())


class SingleLayer:
    """Single layer at one geometry: ``matrix()`` (3M, 3N) node-major, ``apply(f)`` (N, 3) ->
    (M, 3). Rows 3i..3i+2 are the velocity of collocation point i, columns 3j..3j+2 the force
    density of dof j; the 1/(8πη) is included."""

    def __init__(self, surface: BemSurface, points: np.ndarray, wall: bool, viscosity: float,
                 options: BemOptions):
        if not viscosity > 0:
            raise ValueError(f"viscosity must be > 0, got {viscosity!r}")
        if not np.isfinite(points).all():
            raise FloatingPointError("non-finite node coordinates (NaN or inf)")
        self.surface = surface
        self.wall = bool(wall)
        self.viscosity = float(viscosity)
        self.options = options
        #: the adaptive-quadrature radius in element diameters (options, else the element's)
        self.near_ratio = float(surface.near_ratio if options.near_ratio is None
                                else options.near_ratio)
        #: the far-rule radius in element diameters (options, else the element's)
        self.far_ratio = float(surface.far_ratio if options.far_ratio is None
                               else options.far_ratio)
        self.green = greens.BLAKE if wall else greens.OSEEN
        self.data = surface._data_fn(points)
        self.targets = kernel_input(surface._targets_fn(points))
        if self.wall:
            # the surface points (collocation targets) decide: for Loop the ``points`` are
            # control points off the surface, which may lie below the wall while the limit
            # surface does not (the net sticks out at a coarse prolate tip)
            low = float(self.targets[:, WALL_AXIS].min())
            if low <= 0.0:
                raise WallContactError(
                    f"a surface point lies on or below the wall y = 0 (lowest y = {low:.4g})")
        o = options
        t0 = time.perf_counter()
        if surface.far_shared is not None and o.far_degree == 2:
            fp, fw, self.elem_src, n_src = surface.far_shared
        else:
            fp, fw = triangle_quadrature(o.far_degree)
            n_src = self.data[1].shape[0] * fp.shape[0]
            self.elem_src = np.arange(n_src, dtype=np.int64).reshape(-1, fp.shape[0])
        self.elem_src = kernel_input(self.elem_src, np.int64)
        fp, fw = kernel_input(fp), kernel_input(fw)
        mp, mw = (kernel_input(a) for a in triangle_quadrature(o.mid_degree))
        self.far_rule = tabulate(surface.element, self.data, fp, fw)
        self.far_sources = far_sources(self.far_rule, self.data[1], self.data[2],
                                       self.elem_src, n_src)
        self.mid_rule = tabulate(surface.element, self.data, mp, mw)
        self.leaf_pts, self.leaf_w = (kernel_input(a) for a in
                                      triangle_quadrature(o.leaf_degree))
        self.duffy = self.duffy_rules(o)
        c = self.targets[surface.corners]  # the corners on the surface (Loop: limit points)
        self.centre = np.ascontiguousarray(c.mean(axis=1))
        self.diam = np.maximum.reduce([np.linalg.norm(c[:, 0] - c[:, 1], axis=1),
                                       np.linalg.norm(c[:, 1] - c[:, 2], axis=1),
                                       np.linalg.norm(c[:, 2] - c[:, 0], axis=1)])
        self.setup_seconds = time.perf_counter() - t0
        self.kernel_evaluations = np.zeros(4, dtype=np.int64)

    @staticmethod
    def duffy_rules(options: BemOptions) -> tuple[np.ndarray, ...]:
        """The singular rule's Gauss-Legendre rules on [0, 1], (x, w) pairs: ``n_duffy``
        points (both directions of curved and Loop elements, the angular one of flat
        triangles), then the radial ones of flat triangles at the wall
        (``n_duffy_flat_radial``) and in free space (1 point, exact there); with
        ``n_duffy_flat_radial`` None all three are the ``n_duffy`` rule."""
        def rule(n):
            x, w = np.polynomial.legendre.leggauss(n)
            return 0.5 * (x + 1.0), 0.5 * w

        full = rule(options.n_duffy)
        if options.n_duffy_flat_radial is None:
            return full + full + full
        return full + rule(options.n_duffy_flat_radial) + rule(1)

    @property
    def shape(self) -> tuple[int, int]:
        return 3 * self.targets.shape[0], 3 * self.surface.n_dofs

    @property
    def scale(self) -> float:
        """1/(8πη), the factor in front of the integral."""
        return 1.0 / (8.0 * np.pi * self.viscosity)

    def element_weights(self) -> np.ndarray:
        """(E, nmax) W_ea = ∫_e N_a dS, by the intermediate (``mid_degree``) rule."""
        _, wj, N = self.mid_rule
        return np.einsum("eq,eqa->ea", wj, N)

    def pair_blocks(self, pair_ptr: np.ndarray, pair_elem: np.ndarray) -> np.ndarray:
        """(P, nmax, 3, 3) the blocks (1/8πη) ∫_e G(x_i, y) N_a(y) dS(y) of the listed
        (target, element) pairs (CSR by target: ``pair_ptr`` (M + 1,), ``pair_elem`` (P,)),
        by the same rules as the full assembly."""
        o, s = self.options, self.surface
        out = np.empty((pair_elem.size, self.data[1].shape[1], 3, 3))
        counts = np.zeros((self.targets.shape[0], 4), dtype=np.int64)
        pair_blocks_kernel(self.green, s.element, self.data, self.targets,
                           kernel_input(pair_ptr, np.int64),
                           kernel_input(pair_elem, np.int64), s.sing_ptr,
                           s.sing_elem, s.sing_uv, self.centre, self.diam, self.far_rule,
                           self.mid_rule, self.leaf_pts, self.leaf_w, self.duffy,
                           self.far_ratio, self.near_ratio, o.max_depth, self.scale, out, counts)
        self.kernel_evaluations = counts.sum(axis=0)
        return out

    @property
    def matrix_bytes(self) -> int:
        return 8 * self.shape[0] * self.shape[1]

    def _run(self, matrix_mode: bool, density: np.ndarray, out: np.ndarray,
             targets: np.ndarray | None = None) -> None:
        o = self.options
        s = self.surface
        if targets is None:
            targets, ptr, se, suv = self.targets, s.sing_ptr, s.sing_elem, s.sing_uv
        else:  # off-surface targets: nothing is singular, near pairs are refined adaptively
            targets = kernel_input(targets)
            ptr = kernel_input(np.zeros(targets.shape[0] + 1), np.int64)
            se, suv = kernel_input(np.zeros(0), np.int64), kernel_input(np.zeros((0, 2)))
        counts = np.zeros((targets.shape[0], 4), dtype=np.int64)
        if out.dtype == np.float32:
            out, out32 = np.zeros((0, 0)), out
        else:
            out32 = np.zeros((0, 0), dtype=np.float32)
        single_layer_kernel(self.green, s.element, self.data, targets,
                            ptr, se, suv, self.centre, self.diam,
                            self.far_rule, self.far_sources, self.elem_src, self.mid_rule,
                            self.leaf_pts, self.leaf_w,
                            self.duffy, self.far_ratio, self.near_ratio, o.max_depth,
                            matrix_mode, kernel_input(density),
                            1.0 / (8.0 * np.pi * self.viscosity), out, out32, counts)
        self.kernel_evaluations = counts.sum(axis=0)

    def matrix(self, out: np.ndarray | None = None) -> np.ndarray:
        """Dense (3M, 3N) matrix, node-major.

        Args:
            out: optional float64 or float32 array of that shape to fill (overwritten; each
                target's rows are summed in double precision, then stored). Reusing one buffer
                across time steps avoids the page faults of a fresh 0.5 GB allocation, which
                cost as much as the quadrature itself (measured at 2562 nodes).
        """
        if out is None:
            out = np.empty(self.shape)
        elif out.shape != self.shape or out.dtype not in (np.float64, np.float32) \
                or not out.flags.c_contiguous:
            raise ValueError("out must be a C-contiguous float64 or float32 array of shape "
                             f"{self.shape}")
        self._run(True, np.zeros((1, 3)), out)  # (writes every row)
        return out

    def evaluate(self, x: np.ndarray, f: np.ndarray) -> np.ndarray:
        """Velocities (P, 3) at arbitrary points ``x`` (P, 3) off the surface (inside or
        outside) for the nodal density ``f`` (N, 3); points near the surface are handled by the
        adaptive rule."""
        f = np.ascontiguousarray(f, dtype=np.float64).reshape(self.surface.n_dofs, 3)
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)
        out = np.zeros((x.shape[0], 3))
        self._run(False, f, out, x)
        return out

    def apply(self, f: np.ndarray) -> np.ndarray:
        """Velocities (M, 3) at the collocation points for the nodal density ``f`` (N, 3),
        matrix-free."""
        f = np.ascontiguousarray(f, dtype=np.float64).reshape(self.surface.n_dofs, 3)
        out = np.zeros((self.targets.shape[0], 3))
        self._run(False, f, out)
        return out


def single_layer(mesh: SurfaceMesh, wall: bool = False, viscosity: float = 1.0,
                 options: BemOptions | None = None) -> SingleLayer:
    """Single layer on a P1 (3-node) or P2 (6-node) mesh, collocated at its nodes.

    Args:
        mesh: the surface; order 1 gives flat triangles with a linear density, order 2 curved
            triangles with a quadratic density.
        wall: Blake's tensor for the no-slip wall y = 0 instead of the Oseen tensor.
        viscosity: η.

    Returns:
        :class:`SingleLayer` with ``matrix()`` and ``apply(f)``.
    """
    return BemSurface.from_mesh(mesh).single_layer(mesh.points, wall, viscosity, options)
