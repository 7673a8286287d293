"""Rigid rotating tool: exact distances, motion, penalty contact, friction, torque, energy."""
import dataclasses
import math
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import meshio
import numpy as np
import pytest
from jax import lax

from spg_jax.contact import (ContactParams, FrictionDrill, ToolMotion, TriangleSurface,
                             brute_force_signed_distance, friction_coefficient, tool_contact)

DRILL = FrictionDrill()
# default profile: tip cone to (r, z) = (1, 1) mm, forming cone to (2.65, 5) mm, cylinder to
# z = 11 mm, shoulder face out to r = 5 mm, collar to z = 15 mm
RT, RC, RS = 1.0e-3, 2.65e-3, 5.0e-3
Z1, Z2, Z3, Z4 = 1.0e-3, 5.0e-3, 11.0e-3, 15.0e-3
MM = 1e-3
STILL = ToolMotion.create(0.0, 0.0)

sdf = jax.jit(lambda geom, p: geom.signed_distance(p))
# gradient of the gap per point [N, 3]
gap_grad = jax.jit(jax.vmap(jax.grad(lambda geom, q: geom.signed_distance(q[None])[0][0], 1),
                            in_axes=(None, 0)))
contact = jax.jit(tool_contact)
pose_at = jax.jit(lambda motion, t: motion.pose(t))
# d/dt of (angle, origin) and of tool-fixed points p [N, 3] mapped to the world
pose_rate = jax.jit(jax.jacfwd(lambda t, motion: (motion.pose(t).angle, motion.pose(t).origin)))
world_rate = jax.jit(jax.jacfwd(lambda t, motion, p: motion.pose(t).to_world(p)))


def at_azimuth(r, z, phi):
    """Points [.., 3] at radius r, height z, azimuth phi (tool frame)."""
    r, z, phi = np.broadcast_arrays(r, z, phi)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def offset_from_segment(a, b, frac, delta):
    """(r, z) point at fraction frac along the profile segment a -> b, moved by delta along its
    outward normal (the profile is counter-clockwise, so outward = (dz, -dr) / L)."""
    a, b = np.asarray(a), np.asarray(b)
    d = b - a
    n = np.array([d[1], -d[0]]) / np.linalg.norm(d)
    return a + np.asarray(frac)[..., None] * d + np.asarray(delta)[..., None] * n, n


# ------------------------------------------------------------------ parametric drill geometry

def test_drill_profile_and_validation():
    np.testing.assert_allclose(DRILL.profile(), [[0, 0], [RT, Z1], [RC, Z2], [RC, Z3], [RS, Z3],
                                                 [RS, Z4], [0, Z4]], rtol=0, atol=1e-18)
    for bad in (dict(tip_angle=0.0), dict(cylinder_diameter=12e-3), dict(cylinder_length=0.0)):
        with pytest.raises(ValueError):
            dataclasses.replace(DRILL, **bad).validated()


def test_drill_distance_hand_computed():
    """Points near every segment, both sides, the axis, the tip and the corners."""
    cases = []  # (r, z, expected gap, expected 2-D normal or None)
    for a, b in [((0, 0), (RT, Z1)), ((RT, Z1), (RC, Z2)), ((RC, Z2), (RC, Z3)),
                 ((RC, Z3), (RS, Z3)), ((RS, Z3), (RS, Z4)), ((RS, Z4), (0, Z4))]:
        for delta in (0.1 * MM, -0.1 * MM):
            q, n = offset_from_segment(a, b, 0.5, delta)
            cases.append((q[0], q[1], delta, n))
    # forming cone from the axis point (0, 3 mm): distance to the cone's line |cross| / length
    ab, aq = np.array([RC - RT, Z2 - Z1]), np.array([0 - RT, 3 * MM - Z1])
    cases += [
        (0.0, -1 * MM, 1 * MM, (0, -1)),                 # below the tip, on the axis
        (0.3 * MM, -0.4 * MM, 0.5 * MM, (0.6, -0.8)),    # tip apex region
        (0.0, 8 * MM, -RC, None),                        # axis inside: cylinder wall nearest
        (0.0, 3 * MM, -abs(ab[0] * aq[1] - ab[1] * aq[0]) / np.linalg.norm(ab), None),
        (RC + 0.1 * MM, Z3 - 0.3 * MM, 0.1 * MM, (1, 0)),   # concave corner: cylinder nearer
        (RC + 0.3 * MM, Z3 - 0.1 * MM, 0.1 * MM, (0, -1)),  # concave corner: shoulder face nearer
        (RS + 0.3 * MM, Z3 - 0.4 * MM, 0.5 * MM, (0.6, -0.8)),  # convex shoulder corner
        (RS + 0.3 * MM, Z4 + 0.4 * MM, 0.5 * MM, (0.6, 0.8)),   # convex top corner
        (4.5 * MM, 12 * MM, -0.5 * MM, (1, 0)),          # inside the collar
        (RC, 8 * MM, 0.0, (1, 0)),                       # on the cylinder
    ]
    r, z, expected, n2 = zip(*cases)
    phi = np.linspace(0.3, 5.9, len(cases))  # every point at its own azimuth
    p = at_azimuth(np.array(r), np.array(z), phi)
    gap, normal, unresolved = sdf(DRILL, jnp.asarray(p))
    # exact formulas on mm-scale coordinates: float64 round-off is ~1e-19 m
    np.testing.assert_allclose(gap, expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-12)
    assert not np.any(unresolved)
    for k, n in enumerate(n2):
        if n is not None:
            want = [n[0] * np.cos(phi[k]), n[0] * np.sin(phi[k]), n[1]]
            np.testing.assert_allclose(normal[k], want, atol=1e-12)


def test_drill_gradient_is_the_normal_and_finite_on_the_axis():
    rng = np.random.default_rng(1)
    p = jnp.asarray(rng.uniform([-6 * MM, -6 * MM, -1 * MM], [6 * MM, 6 * MM, 16 * MM], (64, 3)))
    _, normal, _ = sdf(DRILL, p)
    # on the axis: inside (cylinder nearest, radial direction undefined), below the tip, the tip
    on_axis = jnp.array([[0.0, 0.0, 8 * MM], [0.0, 0.0, -1 * MM], [0.0, 0.0, 0.0]])
    grad = gap_grad(DRILL, jnp.concatenate([p, on_axis]))
    np.testing.assert_allclose(grad[:64], normal, atol=1e-12)  # same formula, round-off only
    assert np.all(np.isfinite(grad[64:]))
    np.testing.assert_allclose(grad[64:66], [[0, 0, 0], [0, 0, -1]], atol=1e-12)
    # central differences, h = 1 nm: truncation ~ (h / distance)^2, round-off 1e-19 m / 1e-9 m
    # = 1e-10; random points lie far from the medial-axis kinks
    h = 1e-9
    fd = np.stack([(sdf(DRILL, p + h * e)[0] - sdf(DRILL, p - h * e)[0]) / (2 * h)
                   for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(fd, normal, atol=1e-6)


# ------------------------------------------------------------------ triangle surface

N_THETA = 48
FACET = RS * (1 - math.cos(math.pi / N_THETA))  # max deviation of the inscribed facets (m)
MARGIN = 0.3 * MM


@lru_cache(maxsize=None)
def drill_surface():
    points, tris = DRILL.surface_mesh(N_THETA)
    return TriangleSurface.from_arrays(points, tris, margin=MARGIN)


@lru_cache(maxsize=None)
def sample_points():
    rng = np.random.default_rng(2)
    near_surface = []  # half the samples within 0.5 mm of the surface
    for a, b in zip(np.asarray(DRILL.profile())[:-1], np.asarray(DRILL.profile())[1:]):
        q, _ = offset_from_segment(a, b, rng.uniform(0, 1, 100), rng.uniform(-0.5, 0.5, 100) * MM)
        near_surface.append(at_azimuth(q[:, 0], q[:, 1], rng.uniform(0, 2 * np.pi, 100)))
    box = rng.uniform([-7 * MM, -7 * MM, -2 * MM], [7 * MM, 7 * MM, 17 * MM], (600, 3))
    return jnp.asarray(np.concatenate(near_surface + [box]))


def test_triangle_sdf_matches_brute_force():
    surf = drill_surface()
    p = sample_points()
    gap, normal, unresolved = sdf(surf, p)
    ref_gap, ref_normal = brute_force_signed_distance(surf.vertices, surf.pseudo_normals, p)
    gap, ref_gap, unresolved = map(np.asarray, (gap, ref_gap, unresolved))
    near = gap < surf.far_gap
    assert np.all(near[np.abs(ref_gap) <= MARGIN])  # everything within the margin is evaluated
    assert near.sum() > 500
    # same closest-point arithmetic (ties between triangles agree to round-off, 1e-19 m)
    np.testing.assert_allclose(gap[near], ref_gap[near], rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(normal)[near], np.asarray(ref_normal)[near], atol=1e-9)
    far = ~near
    assert np.all(np.abs(ref_gap[far]) > MARGIN)
    np.testing.assert_array_equal(unresolved[far], ref_gap[far] < 0)  # deep inside: flagged
    assert not np.any(unresolved[near]) and np.any(unresolved)
    # outside the padded grid: no contact, nothing flagged
    g, _, u = sdf(surf, jnp.array([[0.0, 0.0, 1.0], [0.05, 0.0, 0.0]]))
    assert np.all(np.asarray(g) == surf.far_gap) and not np.any(u)


def test_triangle_sdf_matches_the_tool_of_revolution():
    surf = drill_surface()
    p = sample_points()
    gap, normal, _ = sdf(surf, p)
    exact, _, _ = sdf(DRILL, p)
    near = np.asarray(gap) < surf.far_gap
    # the facets lie within FACET of the exact surface (inscribed polygons), so do distances
    err = np.abs(np.asarray(gap) - np.asarray(exact))[near]
    assert err.max() <= FACET * (1 + 1e-9), (err.max(), FACET)
    assert err.max() > 0.3 * FACET  # and the comparison does see the faceting
    # gradient of the gap = outward normal, also through the grid lookup
    # (the normal (p - c) / |p - c| carries the 1e-19 m round-off of p - c over distances down
    # to ~1e-7 m; the gradient is exactly normal to a face)
    np.testing.assert_allclose(gap_grad(surf, p)[near], np.asarray(normal)[near], atol=1e-9)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # meshio's STL sniffing of the garbage file
def test_triangle_surface_from_file_and_bad_meshes(tmp_path):
    points, tris = DRILL.surface_mesh(12)
    good = tmp_path / "drill_mm.stl"
    meshio.write_points_cells(good, points / MM, [("triangle", tris)])
    from_file = TriangleSurface.from_file(good, margin=MARGIN, scale=MM)
    flipped = TriangleSurface.from_arrays(points, tris[:, ::-1], margin=MARGIN)  # turned outward
    p = jnp.array([[0.0, 0.0, -0.1 * MM], [RC + 0.05 * MM, 0.0, 8 * MM], [0.0, 3 * MM, 14.9 * MM]])
    g_file, _ = brute_force_signed_distance(from_file.vertices, from_file.pseudo_normals, p)
    g_flip, _ = brute_force_signed_distance(flipped.vertices, flipped.pseudo_normals, p)
    # the ASCII STL holds the coordinates in full precision; mm -> m scaling rounds at 1e-19 m
    np.testing.assert_allclose(g_file, g_flip, rtol=0, atol=1e-15)
    np.testing.assert_allclose(g_flip, [0.1 * MM, 0.05 * MM, -0.1 * MM], atol=FACET)

    with pytest.raises(ValueError, match="does not exist"):
        TriangleSurface.from_file(tmp_path / "missing.stl", margin=MARGIN)
    (tmp_path / "garbage.stl").write_text("not a mesh\n")
    with pytest.raises(ValueError, match="cannot read"):
        TriangleSurface.from_file(tmp_path / "garbage.stl", margin=MARGIN)
    tet = tmp_path / "tet.vtu"
    meshio.write_points_cells(tet, np.eye(4, 3), [("tetra", np.array([[0, 1, 2, 3]]))])
    with pytest.raises(ValueError, match="no triangle"):
        TriangleSurface.from_file(tet, margin=MARGIN)
    hole = tmp_path / "open.stl"
    meshio.write_points_cells(hole, points, [("triangle", tris[1:])])
    with pytest.raises(ValueError, match="not closed"):
        TriangleSurface.from_file(hole, margin=MARGIN)
    bad = tris.copy()
    bad[0] = bad[0, ::-1]
    with pytest.raises(ValueError, match="consistently oriented"):
        TriangleSurface.from_arrays(points, bad, margin=MARGIN)


# ------------------------------------------------------------------ tool motion

def test_motion_tables_are_integrated_exactly():
    # spin up 0 -> 3000 rpm in 10 ms, hold, down to 1000 rpm at 40 ms; feed 1 -> 3 mm/s
    m = ToolMotion.create([0.0, 3000.0, 3000.0, 1000.0], [1e-3, 3e-3],
                          rpm_time=[0.0, 0.01, 0.03, 0.04], feed_time=[0.0, 0.02])
    revs = {0.005: 0.5 * 1500 * 0.005, 0.02: 0.5 * 3000 * 0.01 + 3000 * 0.01,
            0.05: 0.5 * 3000 * 0.01 + 3000 * 0.02 + 2000 * 0.01 + 1000 * 0.01}  # rev-min
    for t, rm in revs.items():  # exact piecewise quadratics: round-off only
        np.testing.assert_allclose(pose_at(m, t).angle, 2 * np.pi * rm / 60, rtol=1e-13)
    feed_travel = 1e-3 * 0.02 + 0.5 * 2e-3 * 0.02 + 3e-3 * 0.01  # at t = 0.03
    np.testing.assert_allclose(pose_at(m, 0.03).origin, [0, 0, -feed_travel], rtol=1e-13)
    for t in (0.005, 0.025, 0.035):  # d angle / dt = omega, d origin / dt = velocity
        d_angle, d_origin = pose_rate(t, m)
        pose = pose_at(m, t)
        np.testing.assert_allclose(d_angle, pose.omega, rtol=1e-12)
        np.testing.assert_allclose(d_origin, pose.velocity, rtol=1e-12, atol=1e-18)
    with pytest.raises(ValueError, match="strictly increasing"):
        ToolMotion.create([1.0, 2.0], 0.0, rpm_time=[0.0, 0.0])


def test_tool_fixed_points_move_with_the_surface_velocity():
    m = ToolMotion.create([500.0, 3000.0], [2e-3, 1e-3], origin=(1e-3, -2e-3, 0.01),
                          axis=(1.0, 1.0, 1.0), rpm_time=[0.0, 0.01], feed_time=[0.0, 0.01])
    # 20 um inside the cylinder, the shoulder side and the top (deeper than the 6 um facets)
    depth = 20e-6
    q, _ = offset_from_segment((RT, Z1), (RC, Z2), 0.5, -depth)
    p = jnp.asarray(at_azimuth(np.array([RC - depth, RS - depth, 0.0, q[0]]),
                               np.array([8 * MM, 13 * MM, Z4 - depth, q[1]]),
                               np.array([0.2, 2.0, 0.0, 4.0])))
    for geom in (DRILL, drill_surface()):
        gaps = []
        for t in (0.003, 0.02):
            pose = pose_at(m, t)
            x = pose.to_world(p)
            np.testing.assert_allclose(pose.to_local(x), p, atol=1e-17)
            v_fixed = world_rate(t, m, p)  # velocity of the tool-fixed points
            res = contact(x, jnp.zeros_like(x), jnp.full(4, MASS), DT, geom, pose,
                          ContactParams())
            assert np.all(np.asarray(res.in_contact))
            gaps.append(res.gap)
            # the tool velocity at the contact point x_c = x - gap n is that of a rigid body
            x_c = x - res.gap[:, None] * res.normal
            want = v_fixed + pose.omega * jnp.cross(pose.axis, x_c - x)
            np.testing.assert_allclose(res.tool_velocity, want, rtol=1e-11, atol=1e-15)
        # a tool-fixed point has the same gap at every pose (round-off of the transforms)
        np.testing.assert_allclose(gaps[0], gaps[1], rtol=0, atol=1e-17)
        assert np.all(np.asarray(gaps[0]) < -0.5 * depth)


# ------------------------------------------------------------------ contact mechanics

MASS, DT, LOAD = 1e-3, 1e-7, 10.0  # kg, s, N: k = alpha m / dt^2 = 1e10 N/m, load / k = 1 nm
K = 0.1 * MASS / DT**2


@partial(jax.jit, static_argnames="n_steps")
def integrate(x0, v0, mass, dt, f_ext, geom, motion, params, n_steps):
    """Central differences of point masses in tool contact (v at half steps, as integrate.py)."""
    def step(carry, n):
        x, v = carry  # x^n, v^{n-1/2}
        res = tool_contact(x, v, mass, dt, geom, motion.pose(n * dt), params)
        v_new = v + dt * (f_ext + res.force) / mass[:, None]
        k = params.alpha * mass / dt**2
        rec = dict(gap=res.gap, f_n=res.normal_force, f_t=res.friction_force,
                   w_ext=dt * jnp.sum(f_ext * (v + v_new)) / 2,
                   tool_work=dt * res.tool_power, fric=dt * res.friction_dissipation,
                   damp=dt * res.damping_dissipation,
                   pe=jnp.sum(0.5 * k * jnp.where(res.in_contact, res.gap, 0.0) ** 2))
        return (x + dt * v_new, v_new), rec

    (x, v), hist = lax.scan(step, (x0, v0), jnp.arange(n_steps))
    return x, v, hist


N_STEPS = 1000  # every integration: one compilation (4 particles, 1000 steps)


def on_top_face(pen):
    """4 particles on the collar's top face (outward normal +z), penetration pen (m)."""
    return jnp.asarray(at_azimuth(np.full(4, 2 * MM), Z4 - pen, np.linspace(0, 2, 4)))


def test_resting_mass_carries_its_load_with_bounded_penetration():
    x0 = on_top_face(0.0)
    load = LOAD * np.arange(1.0, 5.0)
    f_ext = jnp.asarray(np.stack([0 * load, 0 * load, -load], 1))
    mass = jnp.full(4, MASS)
    _, v, hist = integrate(x0, jnp.zeros_like(x0), mass, DT, f_ext, DRILL, STILL,
                           ContactParams(damping=1.0), N_STEPS)
    pen = -np.asarray(hist["gap"])
    # critically damped penalty spring (period 2 pi / sqrt(0.1) = 20 steps), 1000 steps: at
    # rest; a 1 nm penetration carries the 2e-18 m round-off of z (hence 1e-7)
    np.testing.assert_allclose(pen[-1], load / K, rtol=1e-7)
    np.testing.assert_allclose(hist["f_n"][-1], load, rtol=1e-7)
    assert np.all(pen.max(0) <= 1.01 * load / K)  # damping on approach: (almost) no overshoot
    # residual speed: the round-off force k * 2e-18 m changes v by 2e-12 m/s per step
    assert np.all(np.abs(v) < 1e-10)
    # undamped it oscillates about the same point with amplitude load/k: never deeper than 2x
    _, _, hist0 = integrate(x0, jnp.zeros_like(x0), mass, DT, f_ext, DRILL, STILL,
                            ContactParams(), N_STEPS)
    # the central-difference oscillator's amplitude exceeds the exact one by 1/sqrt(1 - alpha/4)
    bound = 2 * load / K / math.sqrt(1 - 0.1 / 4)
    deepest = (-np.asarray(hist0["gap"])).max(0)
    assert np.all((deepest > 1.9 * load / K) & (deepest <= bound))


def test_sliding_and_sticking_on_a_flat_face():
    """Pressed with LOAD, pulled along the face with pull * mu * LOAD."""
    params = ContactParams(fs=0.2, fd=0.2)
    mu_n = 0.2 * LOAD
    pull = np.array([3.0, 2.0, 0.8, 0.5])
    x0 = on_top_face(LOAD / K)
    f_ext = jnp.asarray(np.stack([pull * mu_n, 0 * pull, -LOAD + 0 * pull], 1))
    _, v, hist = integrate(x0, jnp.zeros_like(x0), jnp.full(4, MASS), DT, f_ext, DRILL, STILL,
                           params, N_STEPS)
    # no normal motion on a flat face; the 1 nm penetration carries the 2e-18 m round-off of z
    np.testing.assert_allclose(hist["f_n"], LOAD, rtol=1e-7)
    slip = np.asarray(v[:, 0])
    f_t = np.asarray(hist["f_t"])[-1]
    # along the pull only: the normal carries the 1e-19 m round-off of the closest point over
    # the 1 nm penetration, a 1e-10 tilt
    np.testing.assert_allclose(f_t[:, 1:], 0.0, atol=1e-9 * LOAD)
    slide = pull > 1  # slip = (pull - 1) mu N t / m = 0.2 and 0.4 m/s, >= 200 v_eps
    assert np.all(slip[slide] > 100 * params.v_eps)
    # the brief's 1 %; here the regularization factor is 1 - 1e-5 at worst
    assert np.all(np.abs(-f_t[slide, 0] / mu_n - 1) < 1e-2)
    # sticks within the regularization: mu N v / sqrt(v^2 + eps^2) = pull mu N. With
    # mu N dt / (m v_eps) = 0.2 < 2 the viscous stick regime is resolved; time constant
    # <= m v_eps 4.6 / (mu N) = 23 steps, so 1000 steps reach the steady slip
    v_stick = params.v_eps * pull / np.sqrt(1 - np.minimum(pull, 0.9) ** 2)
    assert np.all((slip[~slide] > 0) & (slip[~slide] < 2 * params.v_eps))
    np.testing.assert_allclose(slip[~slide], v_stick[~slide], rtol=1e-2)
    np.testing.assert_allclose(-f_t[~slide, 0] / mu_n, pull[~slide], rtol=1e-6)


def test_decay_coefficient_lowers_friction_with_slip():
    params = ContactParams(fs=0.4, fd=0.2, dc=5.0)
    speed = np.array([0.0, 0.05, 0.3, 3.0])
    x = on_top_face(LOAD / K)
    v = jnp.asarray(np.stack([speed, 0 * speed, 0 * speed], 1))
    res = contact(x, v, jnp.full(len(speed), MASS), DT, DRILL, pose_at(STILL, 0.0), params)
    s = np.sqrt(speed**2 + params.v_eps**2)
    mu = 0.2 + 0.2 * np.exp(-5.0 * s)
    ratio = np.linalg.norm(res.friction_force, axis=1) / res.normal_force
    np.testing.assert_allclose(ratio, mu * speed / s, rtol=1e-12, atol=1e-15)  # the formula
    assert np.all(np.diff(ratio[1:]) < 0)  # beyond the regularization, mu falls with slip ...
    assert abs(ratio[-1] - 0.2) < 1e-6  # ... to FD (the exp term is 6e-8 at 3 m/s)
    np.testing.assert_allclose(friction_coefficient(params, 0.0), 0.4)


def shoulder_contact(rpm, feed, axis=(1.0, -2.0, 0.5), t=1e-3, n=4, r=4 * MM):
    """n particles at rest pressing LOAD each on the shoulder face (outward normal -axis) of a
    drill spinning at rpm and feeding at feed, seen at time t on a tilted axis."""
    motion = ToolMotion.create(rpm, feed, origin=(1 * MM, 2 * MM, 3 * MM), axis=axis)
    pose = pose_at(motion, t)
    p = at_azimuth(np.full(n, r), Z3 + LOAD / K, 2 * np.pi * np.arange(n) / n + 0.1)
    return motion, pose, pose.to_world(jnp.asarray(p))


@pytest.mark.parametrize("geom", ["drill", "mesh"])
def test_spinning_shoulder_torque_and_thrust(geom):
    geom = DRILL if geom == "drill" else drill_surface()  # the shoulder face is flat in both
    params = ContactParams(fs=0.25, fd=0.25)
    r, n = 4 * MM, 4
    for rpm in (3000.0, -3000.0):
        _, pose, x = shoulder_contact(rpm, 2e-3)
        res = contact(x, jnp.zeros_like(x), jnp.full(n, MASS), DT, geom, pose, params)
        omega = 2 * np.pi * rpm / 60
        coulomb = n * 0.25 * LOAD * r * np.sign(rpm)
        # slip = omega r = 1.26 m/s: the regularization factor is 1 - 3e-7, hence 1e-6
        assert abs(res.torque / coulomb - 1) < 1e-6
        np.testing.assert_allclose(res.thrust, n * LOAD, rtol=1e-6)  # pushes the tool back
        np.testing.assert_allclose(res.normal_force, LOAD, rtol=1e-6)
        # friction forces cancel around the axis; the tool force is the thrust along the axis
        np.testing.assert_allclose(res.tool_force, n * LOAD * pose.axis, rtol=0, atol=1e-5 * LOAD)
        np.testing.assert_allclose(res.tool_power, omega * res.torque + 2e-3 * res.thrust,
                                   rtol=1e-12)
        np.testing.assert_allclose(res.friction_dissipation, omega * res.torque, rtol=1e-9)
        assert not res.overflow


def test_friction_dissipation_closes_the_energy_balance():
    """Particles dragged by a spinning shoulder while their normal spring oscillates."""
    n = 4
    motion, pose, x0 = shoulder_contact(3000.0, 0.0, axis=(0.0, 0.0, 1.0), t=0.0)
    x0 = x0 - 0.5 * LOAD / K * pose.axis  # half the equilibrium penetration: normal vibration
    params = ContactParams(fs=0.3, fd=0.2, dc=1.0, damping=0.3)
    f_ext = jnp.tile(LOAD * pose.axis, (n, 1))  # pressed onto the shoulder face
    mass = jnp.full(n, MASS)
    v0 = jnp.zeros_like(x0)
    x, v, h = integrate(x0, v0, mass, DT, f_ext, DRILL, motion, params, N_STEPS)
    res_end = contact(x, v, mass, DT, DRILL, pose_at(motion, N_STEPS * DT), params)
    pe_end = jnp.sum(0.5 * K * jnp.where(res_end.in_contact, res_end.gap, 0.0) ** 2)
    d_ke = 0.5 * MASS * float(jnp.sum(v**2))
    d_pe = float(pe_end - h["pe"][0])
    balance = float(h["tool_work"].sum() + h["w_ext"].sum() - h["damp"].sum()) - d_ke - d_pe
    dissipated = float(h["fric"].sum())
    assert d_ke > 0.1 * dissipated  # the particles really are dragged along
    assert float(h["damp"].sum()) > 0
    # forces use v^{n-1/2} while the kinetic energy changes with the mid-step velocity: the
    # mismatch is ~ (dv per step) / (2 slip) = 1e-4 of the dissipation, well inside 1 %
    assert abs(balance / dissipated - 1) < 1e-2, (balance, dissipated)
    assert np.all(np.asarray(h["fric"]) >= 0)


# ------------------------------------------------------------------ gradients

def gradient_setup():
    """Particles on the forming cone and the shoulder of a spinning, feeding, tilted drill,
    moving towards it (so that damping acts): positions, velocities, masses, pose."""
    motion = ToolMotion.create(3000.0, 2e-3, origin=(0.0, 0.0, 1 * MM), axis=(0.3, 0.2, 1.0))
    pose = pose_at(motion, 2e-4)
    q, _ = offset_from_segment((RT, Z1), (RC, Z2), np.array([0.3, 0.7]), -1e-6)
    cone = at_azimuth(q[:, 0], q[:, 1], np.array([0.5, 2.5]))
    shoulder = at_azimuth(np.array([3.5, 4.5]) * MM, Z3 + 2e-6, np.array([1.0, 3.0]))
    p = jnp.asarray(np.concatenate([cone, shoulder]))
    rng = np.random.default_rng(3)
    v = jnp.asarray(rng.normal(0.0, 0.01, (4, 3))) + 0.05 * pose.axis
    return pose.to_world(p), v, jnp.full(4, 1e-6), pose


def reactions(theta, x, v, mass, pose, direction):
    """(thrust, torque) as functions of theta = (fs, fd, alpha, damping, dc, cylinder diameter,
    s), the particles displaced to x + s direction."""
    params = ContactParams(fs=theta[0], fd=theta[1], alpha=theta[2], damping=theta[3],
                           dc=theta[4])
    geom = dataclasses.replace(DRILL, cylinder_diameter=theta[5])
    res = tool_contact(x + theta[6] * direction, v, mass, 3.6e-8, geom, pose, params)
    return jnp.stack([res.thrust, res.torque])


def test_thrust_and_torque_gradients_match_finite_differences():
    x, v, mass, pose = gradient_setup()
    direction = jnp.asarray(np.random.default_rng(4).normal(size=x.shape))
    theta = jnp.array([0.3, 0.2, 0.1, 0.2, 2.0, DRILL.cylinder_diameter, 0.0])
    f = jax.jit(reactions)
    base = f(theta, x, v, mass, pose, direction)
    assert base[0] > 0 and base[1] > 0  # resists the feed and the rotation
    # reverse mode (as jax.grad of a calibration loss), [2, 7]
    jac = jax.jit(jax.jacrev(reactions))(theta, x, v, mass, pose, direction)
    assert np.all(np.asarray(jac) != 0)  # every parameter acts (damping: the particles approach)
    # thrust and torque are smooth (linear or exponential) in the parameters: central
    # differences with a relative step 1e-6 have truncation ~1e-12 and round-off ~1e-10. The
    # position step is 1 nm against 1-2 um penetrations: round-off of the mm-scale gap
    # 1e-19 m / 1e-9 m = 1e-10, curvature terms (1 nm / 1 mm)^2
    steps = np.concatenate([1e-6 * np.asarray(theta[:6]), [1e-9]])
    for i, h in enumerate(steps):
        e = jnp.zeros(7).at[i].set(h)
        fd = (f(theta + e, x, v, mass, pose, direction)
              - f(theta - e, x, v, mass, pose, direction)) / (2 * h)
        np.testing.assert_allclose(jac[:, i], fd, rtol=1e-6, err_msg=f"theta[{i}]")


def test_friction_limit_caps_the_friction_force():
    """With a friction limit L below mu N (LS-DYNA's VC x area) each particle's friction force is
    L (up to the regularization, 1 - 3e-7 at 1.26 m/s of slip) and the torque n L r; a limit above
    mu N changes nothing."""
    params = ContactParams(fs=0.25, fd=0.25)
    r, n = 4 * MM, 4
    _, pose, x = shoulder_contact(3000.0, 0.0)
    v, mass = jnp.zeros_like(x), jnp.full(n, MASS)
    free = tool_contact(x, v, mass, DT, DRILL, pose, params)
    limit = 0.1 * LOAD
    capped = tool_contact(x, v, mass, DT, DRILL, pose, params, friction_limit=jnp.full(n, limit))
    np.testing.assert_allclose(jnp.linalg.norm(capped.friction_force, axis=1), limit, rtol=1e-6)
    np.testing.assert_allclose(capped.torque, n * limit * r, rtol=1e-6)
    np.testing.assert_allclose(capped.normal_force, free.normal_force, rtol=1e-15)
    loose = tool_contact(x, v, mass, DT, DRILL, pose, params, friction_limit=jnp.full(n, LOAD))
    np.testing.assert_array_equal(np.asarray(loose.force), np.asarray(free.force))
