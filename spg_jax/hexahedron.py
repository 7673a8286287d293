"""Eight-node hexahedral finite elements: one-point integration with Flanagan–Belytschko hourglass
control (LS-DYNA's ELFORM 1 with the stiffness form IHQ 4 or the viscous forms IHQ 1-3), for the
``fem`` parts of a scene.

Node order is VTK's (= LS-DYNA's): natural coordinates (-1,-1,-1), (1,-1,-1), (1,1,-1), (-1,1,-1),
then the same four at zeta = +1.

Uniform gradient (Flanagan & Belytschko 1981). The element's volume V(x) of its trilinear map is
a cubic polynomial of the nodal coordinates, integrated exactly by 2 x 2 x 2 Gauss points; its
derivative is the exact integral of the shape-function gradients,

    b_a = (1/V) dV/dx_a = (1/V) int_e grad N_a dV,        [E, 8, 3] (1/m)

so sum_a b_a = 0 and sum_a x_a (x) b_a = I: the gradient of a linear field is exact on any
element shape, and the nodal forces V sigma b_a of a uniform stress cancel at every interior
node of any mesh (the patch test), which the centroid gradient satisfies only on parallelepipeds.

Hourglass control. One-point integration sees only the linear part of the velocity field; the
four hourglass base vectors Gamma_alpha = (xi eta, eta zeta, zeta xi, xi eta zeta) at the
nodes, made orthogonal to every linear field,

    gamma_a,alpha = Gamma_a,alpha - b_a . (sum_c x_c Gamma_c,alpha)          [E, 8, 4]

measure the rest: the hourglass rate g_i,alpha = sum_a v_a,i gamma_a,alpha [E, 3, 4] (m/s). The
stiffness form accumulates a generalized hourglass force, rotated with the element like the
stress,

    Q^{n+1} = R Q^n + k dt g,      k = QM (lambda + 2 mu) V sum_a |b_a|^2 / 8     (N/m)

(3/16 QM (lambda + 2 mu) h for a cube of side h), and resists with the nodal force
f_a,i = sum_alpha Q_i,alpha gamma_a,alpha. In plastic flow the increment of k follows the
plastic flow the hourglass force must not resist like an elastic material: with the elastic k
throughout (``fem.hourglass_plastic = "elastic"``) the Taylor bar's face spread to 4.9 mm at
QM 0.1 instead of the references' 7.0-7.35 mm (7.2 mm at QM 0). The default "shared_yield"
treats it as the SPG stabilization's "shared_yield": the hourglass force's equivalent shear
stress (``hourglass_shear_sq``) is a further deviatoric component of the element's stress and
the radial return scales both (7.13 mm). Scaling the increment of k by the J2 tangent
H / (3 G + H) instead left the hourglass modes all but free in plastic flow, and that Taylor bar
went unstable at 30 us. It does no work on any linear field (rigid motion,
uniform strain): the patch test is untouched. Its energy 1/2 (Q^n + Q^{n+1}) . g dt is the
history's ``hourglass_energy_J``. QM = 0 leaves the twelve hourglass modes of a free element
unresisted (``element_stiffness`` shows them).

The viscous form (IHQ 1, 2, 3) resists the hourglass rate instead, with no memory:

    Q^{n+1} = a_h dg / dt,      a_h = QM rho c V^(2/3) / 4      (kg/s; LS-DYNA's coefficient)

rho = rho0 V0 / V and c = sqrt((lambda + 2 mu) / rho) the element's current density and
dilatational wave speed, dg the step's hourglass displacement: the force the next step applies
is the damping of the latest half-step velocity. It stores no energy: its work, booked in
``hourglass_energy_J`` with the same trapezoid, is dissipated. It adds no stiffness, so an
element keeps its twelve hourglass modes (damped, not resisted), and plastic flow needs no
special treatment. LS-DYNA's IHQ 1 takes the raw base vectors Gamma, which do work on linear
fields of a distorted element (it fails the patch test there), IHQ 2 the Flanagan–Belytschko
vectors of a centroid gradient, IHQ 3 those of the exact uniform gradient; here all three use
the gamma above, so they coincide and pass the patch test on any element shape. A damper on the
previous half-step velocity limits the step: with lambda_C the largest eigenvalue of a_h gamma
gamma^T and m the lumped share, a pure hourglass mode decays by (1 - dt lambda_C / m) per step,
stable for dt <= 2 m / lambda_C, and ``stable_steps`` takes the smaller of that and the
undamped 2 / omega_e. On a cube of side h, eta = lambda_C / m = 16 QM c / h against omega_e =
2.72 c / h: the damping limit binds above QM 0.17 (LS-DYNA advises keeping the viscous QM at or
below 0.15).

Critical step. With the lumped mass rho V / 8 per node (V / 4 per node of a tetrahedron:
``corner_shares``) the element's stable step is 2 / omega_e,
omega_e^2 the largest eigenvalue of its stiffness over its mass (``element_stable_steps``,
exact on the host at the set-up); the assembled mesh's largest frequency is at most the largest
element's. During an adaptive run the step follows the element's characteristic length
V / A_max (LS-DYNA's for solids) relative to its initial value.

Heat conduction (``conduction``). The temperature is a nodal field; an element's conductance
is integrated in full, 2 x 2 x 2 Gauss points on the current configuration,

    (K T)_a = sum_q w_q det J_q k grad N_a(q) . grad T(q),      grad N_a = J^-T dN_a / dxi,

so it has no zero-energy mode to control (the conductance of one-point integration would have
four per element), K 1 = 0 and K is symmetric positive semi-definite: an insulated mesh keeps
its heat, and a linear temperature field has the exact flux on any element shape. An element's
temperature (its Johnson–Cook softening and adiabatic heating) is the mean of its nodes'; its
plastic heat goes to its corners in their lumped shares of the heat capacity (``corner_shares``).

Element erosion (LS-DYNA's *MAT_ADD_EROSION with EFFEPS): an element whose effective plastic
strain passes ``HexParams.erosion_strain`` is deleted; it keeps no stress or hourglass force. A
node keeps its mass while it is an SPG particle or a corner of a live element; a node that loses
its last element is removed (``removed_nodes``): it flies on force-free and out of the tool
contact, and its mass and momentum are booked as eroded.
"""
from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .fields import in_range, non_negative, parameter
from .linalg3 import adjugate3, det3
from .materials.objective import rotation_matrix
from .neighbors import NeighborList, build_transpose
from .particles import HEX_GAUSS_GRADIENTS, HEX_NODES, hex_volumes
from .shape import SlotTranspose

NATURAL = HEX_NODES
# hourglass base vectors [8, 4]: xi eta, eta zeta, zeta xi, xi eta zeta at the nodes
HOURGLASS_BASE = np.stack([NATURAL[:, 0] * NATURAL[:, 1], NATURAL[:, 1] * NATURAL[:, 2],
                           NATURAL[:, 2] * NATURAL[:, 0], NATURAL[:, 0] * NATURAL[:, 1] * NATURAL[:, 2]], axis=1)
# the six faces of a hexahedron, node indices in cyclic order
FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])
VISCOUS_METHODS = (1, 2, 3)  # IHQ of the viscous form (the three coincide here: module docstring)
HOURGLASS_METHODS = VISCOUS_METHODS + (4,)  # IHQ values implemented; 4: the stiffness form


GAUSS_GRADIENTS = HEX_GAUSS_GRADIENTS  # dN_a / dxi_k [8 Gauss points (weights 1), 8 nodes, 3]
# a tetrahedron (VTK order, positively oriented) as the hexahedron whose bottom face is the
# triangle 0-1-2 (its corners 2 and 3 merged) and whose top face is collapsed to the apex 3
TETRA_CORNERS = np.array([0, 1, 2, 2, 3, 3, 3, 3])


def tetrahedra_as_hexahedra(tets) -> np.ndarray:
    """[T, 8] corners of the collapsed hexahedra (``TETRA_CORNERS``) of tetrahedra [T, 4] (host).

    The trilinear map of a collapsed hexahedron is a valid, positively oriented map onto the
    tetrahedron (its volume is exact), so everything below holds for it: its uniform gradient,
    summed over each node's corners, is the constant-strain tetrahedron's gradient (the only
    one exact on the four nodes' linear fields), and every velocity of four nodes is linear,
    so its hourglass rate is zero: a one-point, constant-strain tetrahedron (LS-DYNA ELFORM 10).
    """
    return np.asarray(tets)[:, TETRA_CORNERS]


def corner_merge(elements) -> np.ndarray:
    """[E, 8, 8] (-): T[e, a, j] = 1 when corner a of element e is its j-th distinct node (in
    the order of first appearance), for sums over the nodes of a collapsed element (host)."""
    elements = np.asarray(elements)
    first = np.argmax(elements[:, :, None] == elements[:, None, :], axis=2)  # [E, 8] first corner of the same node
    rank = np.cumsum(first == np.arange(8), axis=1) - 1  # at a first corner: its node's place
    return np.eye(8)[np.take_along_axis(rank, first, axis=1)]


def corner_shares(elements) -> np.ndarray:
    """[E, 8] (-): each corner's fraction of its element's mass, volume and heat capacity: the
    element's share spread equally over its distinct nodes (1/8 on a hexahedron, 1/4 per node of
    a tetrahedron), split among the corners a node occupies (host)."""
    merge = corner_merge(elements)
    distinct = merge.sum(axis=1) > 0  # [E, 8] which of the 8 node places are used
    multiplicity = merge.sum(axis=1)  # [E, 8] corners per node place
    per_corner = np.einsum("eaj,ej->ea", merge, 1.0 / np.where(distinct, multiplicity, 1.0))
    return per_corner / distinct.sum(axis=1, keepdims=True)


def _jacobians(xe):
    """J [E, 8, 3, 3] = dx / dxi at the 2 x 2 x 2 Gauss points of hexahedra xe [E, 8, 3] (m)."""
    return jnp.einsum("eai,qak->eqik", xe, jnp.asarray(GAUSS_GRADIENTS, xe.dtype))


def volumes(xe):
    """Exact volumes [E] (m^3) of hexahedra with corners xe [E, 8, 3] (m): 2 x 2 x 2 Gauss
    quadrature of det J, exact for the trilinear map."""
    return jnp.sum(det3(_jacobians(xe)), axis=1)


def uniform_gradient(xe):
    """(V [E] m^3, b [E, 8, 3] 1/m): volume and Flanagan–Belytschko uniform gradient dV/dx_a / V
    of hexahedra xe [E, 8, 3] (m), in closed form: V = sum_q det J_q over the Gauss points, and
    d det J / dJ is the cofactor matrix, so dV/dx_a,i = sum_q sum_k cof(J_q)_ik dN_a/dxi_k (q).
    V is not guarded: the caller flags inverted elements."""
    grads = jnp.asarray(GAUSS_GRADIENTS, xe.dtype)
    jac = _jacobians(xe)
    cofactor = jnp.swapaxes(adjugate3(jac), -1, -2)
    vol = jnp.sum(det3(jac), axis=1)
    dvol = jnp.einsum("eqik,qak->eai", cofactor, grads)
    ok = vol > 0
    return vol, dvol / jnp.where(ok, vol, 1.0)[:, None, None]


def hourglass_vectors(xe, b):
    """gamma [E, 8, 4] (-): the hourglass base vectors made orthogonal to linear fields, for
    corners xe [E, 8, 3] (m) and uniform gradients b [E, 8, 3] (1/m)."""
    base = jnp.asarray(HOURGLASS_BASE, xe.dtype)
    moments = jnp.einsum("eai,ah->eih", xe, base)  # sum_c x_c Gamma_c [E, 3, 4]
    return base[None] - jnp.einsum("eai,eih->eah", b, moments)


def characteristic_length(xe):
    """V / A_max [E] (m): volume over the largest face area (LS-DYNA's length for solids); the
    area of a warped face is |d1 x d2| / 2 of its diagonals."""
    vol = volumes(xe)
    f = xe[:, FACES]  # [E, 6, 4, 3]
    area = 0.5 * jnp.linalg.norm(jnp.cross(f[:, :, 2] - f[:, :, 0], f[:, :, 3] - f[:, :, 1]), axis=-1)
    return vol / jnp.max(area, axis=1)


def hourglass_stiffness(qm, lame_lambda, shear_modulus, vol, b):
    """k [E] (N/m) = QM (lambda + 2 mu) V sum_a |b_a|^2 / 8 (module docstring)."""
    return qm * (lame_lambda + 2.0 * shear_modulus) * vol * jnp.sum(b * b, axis=(1, 2)) / 8.0


def hourglass_viscosity(qm, lame_lambda, shear_modulus, density0, vol0, vol):
    """a_h [E] (kg/s) = QM rho c V^(2/3) / 4 of the viscous form (module docstring): rho = rho0 V0 / V
    the element's current density (kg/m^3), c = sqrt((lambda + 2 mu) / rho) its dilatational wave
    speed; vol0, vol [E] (m^3) its set-up and current volumes (an inverted element, vol <= 0,
    keeps its set-up value: the mechanics flags it)."""
    vol = jnp.where(vol > 0, vol, vol0)
    rho = density0 * vol0 / vol
    return 0.25 * qm * jnp.sqrt(rho * (lame_lambda + 2.0 * shear_modulus)) * vol ** (2.0 / 3.0)


def element_stiffness(xe, lame_lambda, shear_modulus, qm):
    """Linear stiffness [E, 24, 24] (N/m) of one-point hexahedra xe [E, 8, 3] (m) about their
    unstressed state: V b^T C b of the isotropic elastic moduli (Pa; scalars or [E]) plus the
    hourglass stiffness k gamma gamma^T on each component; rows and columns (node a, component
    i) as 3a + i."""
    vol, b = uniform_gradient(xe)
    gamma = hourglass_vectors(xe, b)
    k = hourglass_stiffness(qm, lame_lambda, shear_modulus, vol, b)
    eye = jnp.eye(3, dtype=xe.dtype)
    bb = jnp.einsum("eak,ebk->eab", b, b)
    lam = jnp.reshape(lame_lambda, jnp.shape(lame_lambda) + (1,) * 4)  # [E] -> [E, 1, 1, 1, 1]
    mu = jnp.reshape(shear_modulus, jnp.shape(shear_modulus) + (1,) * 4)
    K = (lam * jnp.einsum("eai,ebj->eaibj", b, b) + mu * jnp.einsum("eaj,ebi->eaibj", b, b)
         + mu * jnp.einsum("eab,ij->eaibj", bb, eye)) * vol[:, None, None, None, None]
    K = K + jnp.einsum("e,eah,ebh,ij->eaibj", k, gamma, gamma, eye)
    return K.reshape(xe.shape[0], 24, 24)


def element_rates(xe, density, lame_lambda, shear_modulus, qm, ihq: int = 4, elements=None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(lambda_K [E] N/m, lambda_C [E] kg/s): the largest eigenvalues of each element's stiffness and
    of its hourglass damping matrix a_h gamma gamma^T (zero for the stiffness form) over its
    distinct nodes, for corners xe [E, 8, 3] (m) at rest; host, float64; density (kg/m^3) and the
    moduli (Pa) scalars or [E]. elements [E, 8]: the corners' node indices (``corner_merge``: the
    corners of a collapsed element add up), default eight distinct nodes. The viscous form adds
    no stiffness."""
    xe = np.asarray(xe, np.float64)
    viscous = ihq in VISCOUS_METHODS
    lame_lambda, shear_modulus = np.asarray(lame_lambda, np.float64), np.asarray(shear_modulus, np.float64)
    K = np.asarray(element_stiffness(jnp.asarray(xe), lame_lambda, shear_modulus, 0.0 if viscous else float(qm)))
    merge = np.broadcast_to(np.eye(8), (xe.shape[0], 8, 8)) if elements is None else corner_merge(elements)
    merge3 = np.einsum("eaj,ik->eaijk", merge, np.eye(3)).reshape(xe.shape[0], 24, 24)
    lam_k = np.linalg.eigvalsh(np.einsum("eaj,eab,ebk->ejk", merge3, K, merge3))[:, -1]
    if not viscous:
        return lam_k, np.zeros_like(lam_k)
    vol, b = uniform_gradient(jnp.asarray(xe))
    gamma = np.einsum("eaj,eah->ejh", merge, np.asarray(hourglass_vectors(jnp.asarray(xe), b)))
    a_h = np.asarray(hourglass_viscosity(float(qm), lame_lambda, shear_modulus, np.asarray(density, np.float64), vol,
                                         vol))
    return lam_k, a_h * np.linalg.eigvalsh(np.einsum("eah,eag->ehg", gamma, gamma))[:, -1]


def node_shares(elements) -> np.ndarray:
    """[E] (-): the lumped share of each distinct node in its element's mass (1/8 for a
    hexahedron, 1/4 for a tetrahedron; ``corner_shares``), for the stable step (host)."""
    return 1.0 / (corner_merge(elements).sum(axis=1) > 0).sum(axis=1)


def stable_steps(share, lam_k, lam_c) -> np.ndarray:
    """[E] (s): min(2 / omega, 2 / eta), omega = sqrt(lambda_K / m), eta = lambda_C / m, with a
    lumped share m [E] (kg) per node (``element_rates``). The viscous force acts on the
    hourglass modes, which the one-point stiffness does not see, and the stiffness on the linear
    fields, which the viscous force does not see (exactly so on a parallelepiped): an undamped
    mode is stable up to 2 / omega, a pure damper on the previous half-step velocity (a mode
    decays by 1 - dt eta per step) up to 2 / eta."""
    step_k = 2.0 / np.sqrt(lam_k / share)
    lam_c = np.asarray(lam_c, float)
    return np.where(lam_c > 0, np.minimum(step_k, 2.0 * share / np.where(lam_c > 0, lam_c, 1.0)), step_k)


def share_for_step(dt, lam_k, lam_c) -> np.ndarray:
    """[E] (kg): the smallest lumped share m whose ``stable_steps`` reaches dt (s):
    max(lambda_K dt^2 / 4, lambda_C dt / 2)."""
    return np.maximum(np.asarray(lam_k, float) * dt ** 2 / 4.0, np.asarray(lam_c, float) * dt / 2.0)


def element_stable_steps(xe, density, lame_lambda, shear_modulus, qm, ihq: int = 4, elements=None) -> np.ndarray:
    """[E] (s): each element's stable step with its lumped mass, density V / 8 per node of a
    hexahedron, V / 4 of a tetrahedron (host, float64; ``element_rates``, ``stable_steps``):
    2 / omega_e for the stiffness form. elements [E, 8]: as for ``element_rates``."""
    fraction = 0.125 if elements is None else node_shares(elements)
    share = np.asarray(density, np.float64) * hex_volumes(np.asarray(xe, np.float64)) * fraction
    return stable_steps(share, *element_rates(xe, density, lame_lambda, shear_modulus, qm, ihq, elements))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HexParams:
    """Parameters of the fem parts (pytree; LS-DYNA names in brackets).

    qm: hourglass coefficient [QM] of the stiffness form (-); erosion_strain: effective plastic
    strain at which an element is deleted [*MAT_ADD_EROSION EFFEPS] (-, 0 = no erosion).
    """

    qm: float = parameter(0.1, "-", "hourglass coefficient of the stiffness form (LS-DYNA QM; its default 0.1, "
                          "k = QM (lambda + 2 mu) V sum |b_a|^2 / 8); 0 = no hourglass control", in_range(0.0, 0.5),
                          key="QM", default=0.1)
    erosion_strain: float = parameter(0.0, "-", "element erosion: an element whose effective plastic strain reaches "
                                      "this value is deleted (LS-DYNA *MAT_ADD_EROSION EFFEPS); 0 = no erosion",
                                      non_negative, key="EFFEPS", default=0.0)


@partial(jax.tree_util.register_dataclass,
         data_fields=["elements", "node_slots", "length0", "spg_node", "volume0", "corner_share"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class HexMesh:
    """The hexahedra of a run (static pytree).

    elements: [E, 8] int32 node indices (VTK order); node_slots: ``SlotTranspose`` [N, KE] of the
    flat corner index 8 e + a at each node (the element-to-node sum as a gather); length0: [E]
    characteristic lengths at the set-up (m); spg_node: [N] bool, the node is an SPG particle
    (it keeps its mass whatever happens to its elements); volume0: [E] volumes at the set-up
    (m^3); corner_share: [E, 8] each corner's share of its element's mass, heat capacity and
    weight in nodal means (``corner_shares``: 1/8 on a hexahedron; a tetrahedron, a collapsed
    hexahedron, gives each of its four nodes 1/4).
    """

    elements: jax.Array
    node_slots: SlotTranspose
    length0: jax.Array
    spg_node: jax.Array
    volume0: jax.Array
    corner_share: jax.Array


@partial(jax.tree_util.register_dataclass,
         data_fields=["sigma", "history", "hourglass", "eroded", "e_hourglass", "eroded_mass", "eroded_momentum"],
         meta_fields=[])
@dataclasses.dataclass(frozen=True)
class HexState:
    """The hexahedra's evolving state.

    sigma: [E, 3, 3] Cauchy stress (Pa); history: material history ([E] arrays, e.g. "eps_p");
    hourglass: [E, 3, 4] generalized hourglass force Q (N); eroded: [E] bool deleted elements;
    e_hourglass: hourglass energy (J, float64); eroded_mass: mass of the removed nodes (kg,
    float64); eroded_momentum: [3] their momentum when removed (N s, float64).
    """

    sigma: jax.Array
    history: dict
    hourglass: jax.Array
    eroded: jax.Array
    e_hourglass: jax.Array
    eroded_mass: jax.Array
    eroded_momentum: jax.Array


def node_slots(elements: np.ndarray, n_nodes: int) -> SlotTranspose:
    """The corners of every node (host): ``SlotTranspose`` [n_nodes, KE] of flat indices 8 e + a,
    the transpose of the elements as a gather list (``neighbors.build_transpose``)."""
    idx = jnp.asarray(elements, jnp.int32)
    full = jnp.ones(idx.shape, bool)
    tr = build_transpose(NeighborList(idx, full, jnp.full(idx.shape[0], 8, jnp.int32), jnp.asarray(False)), n_nodes)
    return SlotTranspose(tr.slot, tr.mask)


def init_hex_state(n_elements: int, material: str, dtype, temperature=None) -> HexState:
    """Unstressed elements; history "eps_p" for Johnson–Cook, and "T" at temperature (K) where
    the material heats adiabatically."""
    history = {"eps_p": jnp.zeros(n_elements, dtype)} if material == "johnson_cook" else {}
    if temperature is not None:
        history["T"] = jnp.full(n_elements, temperature, dtype)
    e64 = jnp.zeros((), jnp.float64)
    return HexState(sigma=jnp.zeros((n_elements, 3, 3), dtype), history=history,
                    hourglass=jnp.zeros((n_elements, 3, 4), dtype), eroded=jnp.zeros(n_elements, bool),
                    e_hourglass=e64, eroded_mass=e64, eroded_momentum=jnp.zeros(3, jnp.float64))


def resisting_force(mesh: HexMesh, hs: HexState, x):
    """Internal + hourglass force of the elements on the nodes [N, 3] (N), at positions x [N, 3]
    (m): sum over a node's corners of V sigma b_a + Q gamma_a; deleted elements exert none."""
    xe = x[mesh.elements]
    vol, b = uniform_gradient(xe)
    gamma = hourglass_vectors(xe, b)
    f = vol[:, None, None] * jnp.einsum("eij,eaj->eai", hs.sigma, b) + jnp.einsum("eih,eah->eai", hs.hourglass, gamma)
    f = jnp.where(hs.eroded[:, None, None], 0.0, f)
    return mesh.node_slots.sum(f)


def kinematics(mesh: HexMesh, x_mid, du):
    """Strain and spin increments of the elements over a step: (d_eps [E, 3, 3], d_omega
    [E, 3, 3], V_mid [E] m^3, gamma_mid [E, 8, 4], b_mid [E, 8, 3]) from the displacement
    increments du [N, 3] (m) on the mid-step configuration x_mid [N, 3] (m)."""
    xe = x_mid[mesh.elements]
    vol, b = uniform_gradient(xe)
    dL = jnp.einsum("eai,eaj->eij", du[mesh.elements], b)
    d_eps = 0.5 * (dL + jnp.swapaxes(dL, -1, -2))
    d_omega = 0.5 * (dL - jnp.swapaxes(dL, -1, -2))
    return d_eps, d_omega, vol, hourglass_vectors(xe, b), b


def hourglass_displacement(mesh: HexMesh, du, gamma):
    """dg [E, 3, 4] (m): the step's hourglass displacement sum_a du_a gamma_a of the nodes'
    increments du [N, 3] (m) on the hourglass vectors gamma [E, 8, 4]."""
    return jnp.einsum("eai,eah->eih", du[mesh.elements], gamma)


def hourglass_increment(hs: HexState, params: HexParams, lame_lambda, shear_modulus, d_omega, vol, b):
    """(R Q^n [E, 3, 4] N, k [E] N/m): the stiffness form's generalized hourglass force rotated
    by the element's spin (Hughes–Winget) and the elastic hourglass stiffness; Q^{n+1} =
    R Q^n + k dg elastically (``hourglass_displacement``)."""
    k = hourglass_stiffness(params.qm, lame_lambda, shear_modulus, vol, b)
    return jnp.einsum("eij,ejh->eih", rotation_matrix(d_omega), hs.hourglass), k


def hourglass_shear_sq(q, k, vol, shear_modulus):
    """tau^2 [E] (Pa^2): the equivalent shear stress of the hourglass force q [E, 3, 4] (N), from
    equal energies |q|^2 / (2 k) = tau^2 V / (2 G); zero where k = 0."""
    c = k * vol
    ok = c > 0
    return jnp.where(ok, shear_modulus * jnp.sum(q * q, axis=(1, 2)) / jnp.where(ok, c, 1.0), 0.0)


def conduction(mesh: HexMesh, x, T, conductivity, eroded=None):
    """K T [N] (W): the heat each node loses by conduction through the elements (module
    docstring), at positions x [N, 3] (m), temperatures T [N] (K) and conductivity (W/(m K),
    a scalar or [E] per element);
    deleted elements (eroded [E] bool) conduct none. grad N = adj(J)^T dN/dxi / det J, so the
    Gauss point's weight det J divides once: w det J grad N_a . grad T = (adj^T dN_a) . (adj^T
    dN T) / det J (an inverted element, det J <= 0, conducts none; the mechanics flags it)."""
    xe = x[mesh.elements]
    jac = _jacobians(xe)
    det = det3(jac)
    # dN/dxi mapped by the transposed adjugate: det J grad N_a [E, q, 8, 3]
    g = jnp.einsum("eqki,qak->eqai", adjugate3(jac), jnp.asarray(GAUSS_GRADIENTS, xe.dtype))
    gT = jnp.einsum("eqai,ea->eqi", g, T[mesh.elements])
    ok = det > 0
    k = conductivity[:, None] if jnp.ndim(conductivity) else conductivity
    w = jnp.where(ok, k / jnp.where(ok, det, 1.0), 0.0)
    if eroded is not None:
        w = jnp.where(eroded[:, None], 0.0, w)
    flux = jnp.einsum("eq,eqai,eqi->ea", w, g, gT)
    return mesh.node_slots.sum(flux)


def live_nodes(mesh: HexMesh, eroded):
    """[N] bool: nodes that are SPG particles or corners of a live element."""
    live = jnp.broadcast_to(~eroded[:, None], mesh.elements.shape).reshape(-1)
    return mesh.spg_node | jnp.any(mesh.node_slots.mask & live[mesh.node_slots.slot], axis=1)


def nodal_average(mesh: HexMesh, hs: HexState, values, x):
    """[N, ...] the volume-weighted mean over each node's live elements of element values
    [E, ...] at positions x [N, 3] (m), 0 at a node without one (for outputs and probes)."""
    xe = x[mesh.elements]
    w = jnp.where(hs.eroded, 0.0, volumes(xe))
    w8 = w[:, None] * mesh.corner_share
    wv = w8.reshape(w8.shape + (1,) * (values.ndim - 1)) * values[:, None]
    total = mesh.node_slots.sum(w8[..., None])[:, 0]
    ok = total > 0
    scale = jnp.where(ok, 1.0 / jnp.where(ok, total, 1.0), 0.0)
    return mesh.node_slots.sum(wv) * scale.reshape(scale.shape + (1,) * (values.ndim - 1))


def length_factor(mesh: HexMesh, x, eroded):
    """min over live elements of V / A_max at x [N, 3] over its set-up value (-): how far the
    elements' stable step has fallen (1 when every element is deleted)."""
    ratio = characteristic_length(x[mesh.elements]) / mesh.length0
    return jnp.min(jnp.where(eroded, 1.0, ratio))


__all__ = [
    "HexMesh", "HexParams", "HexState", "volumes", "uniform_gradient", "hourglass_vectors", "characteristic_length",
    "element_stiffness", "element_rates", "stable_steps", "share_for_step",
    "element_stable_steps", "hourglass_viscosity", "VISCOUS_METHODS", "TETRA_CORNERS", "tetrahedra_as_hexahedra",
    "corner_merge", "corner_shares", "node_shares", "node_slots", "init_hex_state", "resisting_force", "kinematics",
    "hourglass_displacement", "hourglass_increment", "hourglass_shear_sq", "conduction", "live_nodes", "nodal_average", "length_factor", "HOURGLASS_METHODS",
]
