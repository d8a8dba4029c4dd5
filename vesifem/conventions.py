"""Units, signs and factors used everywhere in vesifem (stated once, tested in tests/).

Units
-----
Lengths are in units of R0 = (3V/4π)^(1/3) (the radius of the sphere of the vesicle's volume).
A scene may set η and κ; the simulation time is then in units of R0 (and η, κ as given), and
the capillary number Ca = ηγ̇R0³/κ fixes the shear rate γ̇ = Ca κ/(η R0³)
(:func:`shear_rate`). A time t is reported dimensionless: as γ̇t for Ca > 0 and as
t κ/(η R0³) for Ca = 0 (:func:`time_scale`). With the defaults η = κ = 1, Ca equals γ̇ and a
time t is reported as Ca·t (for Ca = 0, as t).

Surface orientation and curvature
---------------------------------
* Triangles are ordered counter-clockwise seen from outside: the normal
  n = (x1 - x0) × (x2 - x0) / |...| points out of the enclosed volume, and the enclosed volume
  V = (1/3)∫ x·n dS is positive. :class:`vesifem.geometry.SurfaceMesh` refuses inward meshes.
* Mean curvature H = (κ1 + κ2)/2 with the sign that makes a sphere of radius R have H = +1/R.
  With the second fundamental form b_ab = x_,ab · n (outward n) this is H = -½ g^ab b_ab.
  The Laplace-Beltrami operator gives Δs x = -2H n (the mean-curvature vector points inward on a
  sphere). Gaussian curvature K = det(b)/det(g) (K = 1/R² on a sphere).

Energy and forces
-----------------
* Helfrich energy E = (κ/2) ∫ (2H)² dS (so E = 8πκ for any sphere); no spontaneous curvature and
  no Gaussian-curvature term (a topological constant for closed surfaces).
* Force density: f is the force per unit area *that the membrane exerts on the fluid*,
  defined by δE = -∫ f·δx dS. For the bending energy
  f^κ = κ [2ΔsH + 4H(H² - K)] n (prolate tips are pulled inward, toward the centre).
  Discretely f = -M⁻¹ ∂E/∂X with M the (consistent or lumped) mass matrix of the velocity space
  and X the nodal positions: f is a nodal force *density* (per unit area), not a nodal force.
* Tension γ (a Lagrange multiplier, units κ/R0²): the membrane force it produces is
  f^γ = ∇sγ - 2γH n, in weak form ∫ f^γ·φ dS = -∫ γ ∇s·φ dS, discretely f^γ = -M⁻¹Dᵀγ
  with D the surface-divergence matrix D_{a,(b,k)} = ∫ q_a ∇s·(φ_b e_k) dS. A uniform positive
  tension on a sphere pulls inward (Laplace law): f^γ = -2γ/R n. Note Dᵀ1 is the weak form of
  +2H n, so -M⁻¹Dᵀ1 = -2H n.

Fluid
-----
* Equal inner and outer viscosity η: the membrane velocity is
  v(x) = v∞(x) + (1/8πη) ∫_S G(x, y) · f(y) dS(y).
  G is the Oseen tensor G_ij = δ_ij/r + r_i r_j/r³ (r = x - y), so that (1/8πη)G is the
  Stokeslet of a unit point force. Blake's (1971) tensor adds the image system of a no-slip wall.
* The wall is the plane y = 0 (coordinate index 1) and the fluid lies in y > 0. Its normal is
  e_y; the centroid height h is the centroid's y coordinate.
* Imposed shear v∞ = γ̇ y e_x (γ̇ = Ca); at Ca = 0 no background flow is evaluated.

Arrays
------
* Points are (N, 3) float64, triangles (T, 3) int64 (or (T, 6) for 6-node curved triangles in
  gmsh node order: 3 vertices, then the nodes on edges (0,1), (1,2), (2,0)).
* Vector fields on nodes are (N, 3); flattened vectors and matrices are node-major:
  entry 3i + k is component k of node i.
"""

#: Index of the wall-normal coordinate (the wall is the plane x[WALL_AXIS] = 0).
WALL_AXIS = 1
#: Index of the flow direction of the imposed shear v∞ = γ̇ y e_x.
FLOW_AXIS = 0


def shear_rate(ca: float, kappa: float = 1.0, viscosity: float = 1.0, r0: float = 1.0) -> float:
    """γ̇ = Ca κ / (η R0³): the shear rate of capillary number ``ca`` (1/simulation time)."""
    return ca * kappa / (viscosity * r0**3)


def time_scale(ca: float, kappa: float = 1.0, viscosity: float = 1.0, r0: float = 1.0) -> float:
    """Reported time per simulation time: γ̇ for Ca > 0, κ/(η R0³) (the bending relaxation
    rate) for Ca = 0."""
    return shear_rate(ca, kappa, viscosity, r0) if ca > 0 else kappa / (viscosity * r0**3)
