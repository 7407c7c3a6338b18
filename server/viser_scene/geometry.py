"""Geometry of the 3D boom: where each part sits for a joint angle q
(docs/model/boom.md, §The reference boom).

World frame: x forward, z up, the boom moves in the x–z plane (y = 0), the boom pivot is the
origin. The cylinder base sits at distance ``a`` from the pivot and the rod pin on the boom at
distance ``b``; θ = q + α0 is the angle between the pivot→base and pivot→pin lines, so the
pin-to-pin length is x(q) = √(a² + b² − 2ab cos θ) (:func:`progvalve.boom.kinematics`). The
pin lies on the boom line (at angle q above the horizontal), so the base lies at angle −α0,
almost straight below the pivot. The payload hangs at l_e from the pivot on the line at angle
q − 0.5 rad, which is where its gravity arm l_g(q) = l_e cos(q − 0.5) comes from.

Pure functions of (params, q) and of pressures and commands; no viser import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from progvalve.boom import BoomParams, kinematics

Vec3 = tuple[float, float, float]
Rgb = tuple[int, int, int]

BOOM_LENGTH_M = 1.15
"""Pivot to elbow, along the boom line (drawing only)."""
BARREL_LENGTH_M = 0.40
"""Barrel length from the base pin (drawing only; shorter than x_min)."""
ROD_LENGTH_M = 0.36
"""Rod length back from the rod pin; it stays inside the barrel over the whole stroke."""
BARREL_RADIUS_M = 0.032
"""2 in bore plus the wall."""
ROD_RADIUS_M = 0.0175
"""1-3/8 in rod."""
HEAD_PORT_M = 0.04
"""Distance of the head-side port from the base pin along the cylinder axis."""
ROD_PORT_M = 0.37
"""Distance of the rod-side port from the base pin along the cylinder axis."""
STEEL_KG_M3 = 7850.0
"""Density of the drawn payload sphere, so its size tells its mass."""
GROUND_Z_M = -0.95
MANIFOLD_CENTRE: Vec3 = (-0.45, 0.0, -0.60)
MANIFOLD_SIZE: Vec3 = (0.34, 0.12, 0.10)
VALVE_SPACING_M = 0.065
VALVE_HEIGHT_M = 0.08
VALVE_RADIUS_M = 0.02


def about_y_wxyz(angle_rad: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``angle_rad`` about +y."""
    return (math.cos(angle_rad / 2.0), 0.0, math.sin(angle_rad / 2.0), 0.0)


def about_x_wxyz(angle_rad: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``angle_rad`` about +x (pins lie along y)."""
    return (math.cos(angle_rad / 2.0), math.sin(angle_rad / 2.0), 0.0, 0.0)


def boom_wxyz(q_rad: float) -> tuple[float, float, float, float]:
    """Orientation of the boom frame: +x of the frame at angle q above the horizontal.

    A rotation about +y by ψ takes +x to (cos ψ, 0, −sin ψ), so lifting by q is ψ = −q.
    """
    return about_y_wxyz(-q_rad)


def _axis_wxyz(d: Vec3) -> tuple[float, float, float, float]:
    """Quaternion that turns +z onto the unit vector ``d`` of the x–z plane."""
    return about_y_wxyz(math.atan2(d[0], d[2]))


def _add(p: Vec3, d: Vec3, s: float) -> Vec3:
    return (p[0] + s * d[0], p[1] + s * d[1], p[2] + s * d[2])


@dataclass(frozen=True)
class BoomPose:
    """World placement of the moving parts at one joint angle (m, quaternions wxyz)."""

    q_rad: float
    x_m: float
    """Pin-to-pin length x(q)."""
    s_m: float
    """Piston position s = x − x_min, clipped to the stroke."""
    boom_wxyz: tuple[float, float, float, float]
    base: Vec3
    """Cylinder base pin (fixed)."""
    pin: Vec3
    """Rod pin on the boom."""
    cylinder_wxyz: tuple[float, float, float, float]
    """Orientation of the cylinder frame (its +z runs from base to pin)."""
    rod_offset_m: float
    """Centre of the rod along the cylinder axis, from the base pin."""
    head_port: Vec3
    rod_port: Vec3
    tip: Vec3
    """Payload point, l_e from the pivot."""


def base_point(p: BoomParams) -> Vec3:
    """The cylinder base: distance a from the pivot at angle −α0."""
    return (p.a_m * math.cos(-p.alpha0_rad), 0.0, p.a_m * math.sin(-p.alpha0_rad))


def tip_in_boom_frame(p: BoomParams) -> Vec3:
    """The payload point in the boom frame (angle −0.5 rad from the boom line)."""
    phi = -p.l_g_phase_rad
    return (p.l_e_m * math.cos(phi), 0.0, p.l_e_m * math.sin(phi))


def boom_pose(p: BoomParams, q_rad: float) -> BoomPose:
    """Placement of the boom, cylinder and ports at joint angle ``q_rad`` (clipped to range)."""
    q = min(max(q_rad, p.q_min_rad), p.q_max_rad)
    base = base_point(p)
    pin = (p.b_m * math.cos(q), 0.0, p.b_m * math.sin(q))
    x = kinematics(p, q).x_m
    d = ((pin[0] - base[0]) / x, 0.0, (pin[2] - base[2]) / x)
    tb = tip_in_boom_frame(p)
    c, s = math.cos(q), math.sin(q)
    tip = (c * tb[0] - s * tb[2], 0.0, s * tb[0] + c * tb[2])
    return BoomPose(
        q_rad=q,
        x_m=x,
        s_m=min(max(x - p.x_min_m, 0.0), p.stroke_m),
        boom_wxyz=boom_wxyz(q),
        base=base,
        pin=pin,
        cylinder_wxyz=_axis_wxyz(d),
        rod_offset_m=x - ROD_LENGTH_M / 2.0,
        head_port=_add(base, d, HEAD_PORT_M),
        rod_port=_add(base, d, ROD_PORT_M),
        tip=tip,
    )


def stick_placement(p: BoomParams) -> tuple[Vec3, tuple[float, float, float, float], float]:
    """Centre, orientation (box +x along the stick) and length of the stick, boom frame."""
    elbow = (BOOM_LENGTH_M, 0.0, 0.0)
    tip = tip_in_boom_frame(p)
    dx, dz = tip[0] - elbow[0], tip[2] - elbow[2]
    length = math.hypot(dx, dz)
    centre = (elbow[0] + dx / 2.0, 0.0, elbow[2] + dz / 2.0)
    return centre, about_y_wxyz(-math.atan2(dz, dx)), length


def payload_radius_m(payload_kg: float) -> float:
    """Radius of a steel sphere of the payload's mass (0 for no payload)."""
    if payload_kg <= 0.0:
        return 0.0
    return float(math.cbrt(3.0 * payload_kg / (4.0 * math.pi * STEEL_KG_M3)))


PAYLOAD_LABEL_GAP_M = 0.05
"""Room between the payload sphere and its label below it."""


def payload_label_position(tip: Vec3, radius_m: float) -> Vec3:
    """Where the payload's label goes: straight below the sphere at ``tip`` (world frame), so
    it stays with the sphere at every boom angle."""
    return (tip[0], tip[1], tip[2] - radius_m - PAYLOAD_LABEL_GAP_M)


def valve_positions() -> list[Vec3]:
    """World centres of the five valve bodies on top of the manifold (valve 1 … 5)."""
    cx, cy, cz = MANIFOLD_CENTRE
    top = cz + MANIFOLD_SIZE[2] / 2.0 + VALVE_HEIGHT_M / 2.0
    return [(cx + (i - 2) * VALVE_SPACING_M, cy, top) for i in range(5)]


def manifold_ports() -> tuple[Vec3, Vec3]:
    """Where the head-side (A) and rod-side (B) hoses leave the manifold."""
    cx, cy, cz = MANIFOLD_CENTRE
    x = cx + MANIFOLD_SIZE[0] / 2.0
    return (x, cy - 0.03, cz + 0.02), (x, cy + 0.03, cz - 0.02)


def hose_points(start: Vec3, end: Vec3, sag_m: float = 0.12) -> list[Vec3]:
    """Control points of a hose hanging between two ports (a Catmull-Rom spline)."""
    mid = ((start[0] + end[0]) / 2.0, (start[1] + end[1]) / 2.0, min(start[2], end[2]) - sag_m)
    a = (start[0] + 0.06, start[1], start[2])
    return [start, a, mid, end]


# --------------------------------------------------------------------------- colours

CLOSED_RGB: Rgb = (90, 94, 102)
OPEN_RGB: Rgb = (46, 204, 64)
LOW_P_RGB: Rgb = (33, 102, 172)
MID_P_RGB: Rgb = (247, 247, 247)
HIGH_P_RGB: Rgb = (178, 24, 43)


def _lerp(a: Rgb, b: Rgb, f: float) -> Rgb:
    f = min(max(f, 0.0), 1.0)
    return (
        round(a[0] + (b[0] - a[0]) * f),
        round(a[1] + (b[1] - a[1]) * f),
        round(a[2] + (b[2] - a[2]) * f),
    )


def opening_rgb(u_pct: float) -> Rgb:
    """Valve colour: grey when closed, green when fully open (linear in the command)."""
    if not math.isfinite(u_pct):
        return CLOSED_RGB
    return _lerp(CLOSED_RGB, OPEN_RGB, u_pct / 100.0)


def pressure_rgb(p_pa: float, p_supply_pa: float) -> Rgb:
    """Hose colour on a diverging scale: blue at tank, white at half supply, red at supply."""
    if not math.isfinite(p_pa) or p_supply_pa <= 0.0:
        return MID_P_RGB
    f = p_pa / p_supply_pa
    if f <= 0.5:
        return _lerp(LOW_P_RGB, MID_P_RGB, f / 0.5)
    return _lerp(MID_P_RGB, HIGH_P_RGB, (f - 0.5) / 0.5)


# --------------------------------------------------------------------------- camera

PUMP_CENTRE: Vec3 = (-0.78, 0.0, GROUND_Z_M + 0.1)
TANK_CENTRE: Vec3 = (-0.78, 0.0, GROUND_Z_M + 0.3)
MAX_PAYLOAD_RADIUS_M = 0.12
"""Room left around the tip for the largest payload sphere and its label."""
FRAME_MARGIN = 1.12
"""The drawn extent is framed with this much room (12 %) on every side."""


@dataclass(frozen=True)
class Extent:
    """Axis-aligned box of everything drawn in the x–z plane, over the whole joint range."""

    x_min: float
    x_max: float
    z_min: float
    z_max: float

    @property
    def centre(self) -> Vec3:
        return ((self.x_min + self.x_max) / 2.0, 0.0, (self.z_min + self.z_max) / 2.0)


def scene_extent(p: BoomParams, samples: int = 33) -> Extent:
    """The box the boom sweeps between its end stops, with the manifold, pump and tank."""
    xs = [PUMP_CENTRE[0] - 0.09, MANIFOLD_CENTRE[0] - MANIFOLD_SIZE[0] / 2.0, 0.0]
    zs = [GROUND_Z_M, 0.0]
    r = MAX_PAYLOAD_RADIUS_M
    for i in range(samples):
        q = p.q_min_rad + (p.q_max_rad - p.q_min_rad) * i / (samples - 1)
        pose = boom_pose(p, q)
        elbow = (BOOM_LENGTH_M * math.cos(q), BOOM_LENGTH_M * math.sin(q))
        xs += [elbow[0], pose.tip[0] - r, pose.tip[0] + r]
        zs += [elbow[1] + 0.06, pose.tip[2] - r - 0.1, pose.tip[2] + r]
    return Extent(min(xs), max(xs), min(zs), max(zs))


def side_view(extent: Extent, fov_rad: float, aspect: float) -> tuple[Vec3, Vec3]:
    """Camera position and look-at point of a side view (from −y) that shows all of ``extent``.

    A pinhole camera with vertical field of view ``fov`` and width/height ``aspect`` sees
    half-heights up to d·tan(fov/2) and half-widths up to d·aspect·tan(fov/2) at distance d;
    the distance is the smallest that fits both, times :data:`FRAME_MARGIN`.
    """
    half_w = (extent.x_max - extent.x_min) / 2.0
    half_h = (extent.z_max - extent.z_min) / 2.0
    t = math.tan(fov_rad / 2.0)
    d = FRAME_MARGIN * max(half_h / t, half_w / (max(aspect, 1e-3) * t))
    cx, _, cz = extent.centre
    return (cx, -d, cz), (cx, 0.0, cz)
