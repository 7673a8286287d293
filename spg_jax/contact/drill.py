"""Parametric friction-drill tool of revolution: exact signed distance in the tool frame.

Tool frame (shared by every tool geometry in ``spg_jax.contact``): the spindle axis is the local
+z axis, the tip is at the local origin and the body extends to z > 0, so the tip points to -z
(towards the workpiece when the axis points away from it). The meridian profile in the (r, z)
half-plane, r = sqrt(x^2 + y^2), is the polyline

    (0, 0) -> (r_t, z1) -> (r_c, z2) -> (r_c, z3) -> (r_s, z3) -> (r_s, z4) -> (0, z4)
      tip cone    forming cone   cylinder   shoulder face  shoulder side   top face

with r_t, r_c, r_s the tip, cylinder and shoulder radii, z1 = r_t / tan(tip_angle / 2),
z2 = z1 + forming_length, z3 = z2 + cylinder_length, z4 = z3 + shoulder_length. The solid is the
region it encloses with the axis. The closest point of a surface of revolution to a point lies
in the point's meridian half-plane, so the 3-D distance is the 2-D distance to this polyline:
the signed distance is exact (negative inside), not a bound.

The defaults describe a friction drill for M6-class holes (cylinder diameter 5.3 mm). The
source paper shows the tool in a figure only (docs/drilling.md), so every other dimension is an
assumption chosen to be plausible: a 90° tip cone to 2 mm diameter, a 4 mm forming cone (22.4°
half angle), a 6 mm cylinder (longer than the 1.5 mm sheet plus its bushing) and a 10 mm
shoulder collar 4 mm high (the shank above it is not modelled).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FrictionDrill:
    """Friction-drill tool of revolution (pytree: every dimension is a differentiable leaf).

    tip_angle: included angle of the tip cone (rad), default 90°.
    tip_diameter: diameter where the tip cone meets the forming cone (m), default 2.0 mm.
    forming_length: axial length of the forming cone (m), default 4.0 mm.
    cylinder_diameter: diameter of the cylindrical region (m), default 5.3 mm (M6 class).
    cylinder_length: axial length of the cylindrical region (m), default 6.0 mm.
    shoulder_diameter: diameter of the shoulder collar (m), default 10.0 mm.
    shoulder_length: axial height of the collar above the shoulder face (m), default 4.0 mm.
    All defaults other than the cylinder diameter are assumptions (see the module docstring).
    """

    tip_angle: float = math.pi / 2
    tip_diameter: float = 2.0e-3
    forming_length: float = 4.0e-3
    cylinder_diameter: float = 5.3e-3
    cylinder_length: float = 6.0e-3
    shoulder_diameter: float = 10.0e-3
    shoulder_length: float = 4.0e-3

    def validated(self) -> FrictionDrill:
        """Host check that the profile is a proper tool (returns self, raises ValueError)."""
        t = float(self.tip_angle)
        if not 0.0 < t < math.pi:
            raise ValueError(f"FrictionDrill.tip_angle must be in (0, pi) rad, got {t}")
        d = [float(self.tip_diameter), float(self.cylinder_diameter), float(self.shoulder_diameter)]
        if not 0.0 < d[0] < d[1] < d[2]:
            raise ValueError("FrictionDrill needs 0 < tip_diameter < cylinder_diameter < "
                             f"shoulder_diameter, got {d}")
        for name in ("forming_length", "cylinder_length", "shoulder_length"):
            if not float(getattr(self, name)) > 0.0:
                raise ValueError(f"FrictionDrill.{name} must be > 0, got {getattr(self, name)}")
        return self

    def profile(self) -> jax.Array:
        """Meridian polyline [7, 2] of (r, z) vertices (m), counter-clockwise in (r, z)."""
        rt, rc, rs = self.tip_diameter / 2, self.cylinder_diameter / 2, self.shoulder_diameter / 2
        z1 = rt / jnp.tan(self.tip_angle / 2)
        z2 = z1 + self.forming_length
        z3 = z2 + self.cylinder_length
        z4 = z3 + self.shoulder_length
        zero = jnp.zeros_like(z1)
        r = [zero, rt + zero, rc + zero, rc + zero, rs + zero, rs + zero, zero]
        z = [zero, z1, z2, z3, z3, z4, z4]
        return jnp.stack([jnp.stack(r), jnp.stack(z)], axis=1)

    def bounding_cylinders(self) -> jax.Array:
        """[6, 3] coaxial cylinders (radius, z_min, z_max; m, tool frame) that hold the solid, one
        per profile segment: as wide as the segment's outer end, as high as it spans. A radial
        ray from a point inside leaves the solid through a segment at the point's height, so the
        point is no farther from the axis than that segment's cylinder."""
        v = self.profile()
        a, b = v[:-1], v[1:]
        return jnp.stack([jnp.maximum(a[:, 0], b[:, 0]), jnp.minimum(a[:, 1], b[:, 1]),
                          jnp.maximum(a[:, 1], b[:, 1])], axis=1)

    def signed_distance(self, p):
        """Exact signed distance of points p [N, 3] (m, tool frame) to the tool surface.

        Returns gap [N] (m, negative inside), the outward unit normal [N, 3] (the gradient of the
        gap; on the surface the normal of the closest segment) and unresolved [N] bool (always
        False: the distance is exact everywhere). On the axis, where the radial direction is
        undefined, the local x axis is used; every sqrt and division is guarded so that
        gradients stay finite there.
        """
        r2 = p[:, 0] ** 2 + p[:, 1] ** 2
        off_axis = r2 > 0.0
        r = jnp.where(off_axis, jnp.sqrt(jnp.where(off_axis, r2, 1.0)), 0.0)
        q = jnp.stack([r, p[:, 2]], axis=1)  # [N, 2]
        v = self.profile()
        a, ab = v[:-1], v[1:] - v[:-1]  # [S, 2]
        t = jnp.clip(jnp.einsum("nsk,sk->ns", q[:, None] - a, ab) / jnp.sum(ab**2, 1), 0.0, 1.0)
        diff = q[:, None] - (a + t[..., None] * ab)  # [N, S, 2]
        d2 = jnp.sum(diff**2, axis=2)
        i = jnp.argmin(d2, axis=1)
        diff = jnp.take_along_axis(diff, i[:, None, None], axis=1)[:, 0]
        d2 = jnp.take_along_axis(d2, i[:, None], axis=1)[:, 0]
        sign = jnp.where(_inside_polygon(q, v), -1.0, 1.0)
        on = d2 > 0.0
        d = jnp.where(on, jnp.sqrt(jnp.where(on, d2, 1.0)), 0.0)
        seg_normal = jnp.stack([ab[:, 1], -ab[:, 0]], 1) / jnp.linalg.norm(ab, axis=1)[:, None]
        n2 = jnp.where(on[:, None], sign[:, None] * diff / jnp.where(on, d, 1.0)[:, None],
                       seg_normal[i])
        safe_r = jnp.where(off_axis, r, 1.0)
        ex = jnp.where(off_axis, p[:, 0] / safe_r, 1.0)
        ey = jnp.where(off_axis, p[:, 1] / safe_r, 0.0)
        normal = jnp.stack([n2[:, 0] * ex, n2[:, 0] * ey, n2[:, 1]], axis=1)
        return sign * d, normal, jnp.zeros(p.shape[0], bool)

    def surface_mesh(self, n_theta: int = 64):
        """Host triangulation of the surface with n_theta facets around: (points [P, 3] m,
        triangles [T, 3] int, outward counter-clockwise). Vertices lie on the exact surface, so
        the facets lie within r_s (1 - cos(pi / n_theta)) of it."""
        v = np.asarray(self.profile(), np.float64)
        theta = 2.0 * np.pi * np.arange(n_theta) / n_theta
        ring = np.stack([np.cos(theta), np.sin(theta)], 1)
        rings = v[1:-1]  # the 5 profile vertices off the axis
        pts = [np.zeros((1, 3))]
        pts += [np.column_stack([r * ring, np.full(n_theta, z)]) for r, z in rings]
        pts.append(np.array([[0.0, 0.0, v[-1, 1]]]))
        points = np.concatenate(pts)
        j, jn = np.arange(n_theta), (np.arange(n_theta) + 1) % n_theta
        start = lambda k: 1 + k * n_theta  # first point of ring k
        tris = [np.column_stack([np.zeros(n_theta, int), start(0) + jn, start(0) + j])]
        for k in range(len(rings) - 1):
            lo, hi = start(k), start(k + 1)
            tris.append(np.column_stack([lo + j, lo + jn, hi + jn]))
            tris.append(np.column_stack([lo + j, hi + jn, hi + j]))
        top = np.full(n_theta, len(points) - 1)
        last = start(len(rings) - 1)
        tris.append(np.column_stack([last + j, last + jn, top]))
        return points, np.concatenate(tris)


def _inside_polygon(q, v):
    """Even-odd test [N] bool of 2-D points q [N, 2] against the polygon v [V, 2] closed by the
    edge v[-1] -> v[0] (crossings of the ray towards +r, half-open in z)."""
    a, b = v, jnp.roll(v, -1, axis=0)
    straddle = (a[:, 1] > q[:, 1:2]) != (b[:, 1] > q[:, 1:2])  # [N, E]
    dz = jnp.where(straddle, b[:, 1] - a[:, 1], 1.0)
    r_cross = a[:, 0] + (q[:, 1:2] - a[:, 1]) * (b[:, 0] - a[:, 0]) / dz
    return jnp.sum(straddle & (q[:, 0:1] < r_cross), axis=1) % 2 == 1
