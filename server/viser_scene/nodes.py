"""The viser scene nodes of the boom, its cylinder, the valve manifold and the hoses.

Built once per browser tab on that tab's own ``client.scene`` (so that one tab's replay never
moves another tab's boom); :meth:`BoomNodes.show` moves and recolours them for one sample of
a run. Only the scene's ticker thread calls :meth:`show`, inside the client's ``atomic()`` so
that a frame's updates reach the browser together.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from typing import Any

import numpy as np
import viser

from progvalve.boom import BoomParams
from progvalve_server.viser_scene import geometry as g

VALVE_NAMES = (
    "1 head→tank",
    "2 supply→head",
    "3 head↔rod",
    "4 supply→rod",
    "5 rod→tank",
)
"""Valve numbering of the paper's Fig. 1 (docs/model/valves.md)."""

STEEL_RGB = (150, 156, 166)
BOOM_RGB = (235, 170, 30)
ROD_RGB = (215, 220, 228)
REFERENCE_RGB = (80, 160, 255)


def _pts(points: list[g.Vec3]) -> np.ndarray:
    return np.asarray(points, dtype=np.float32)


class BoomNodes:
    """Handles of the scene nodes; :meth:`show` applies one sample."""

    def __init__(
        self,
        scene: viser.SceneApi,
        atomic: Callable[[], AbstractContextManager[None]],
        params: BoomParams,
    ) -> None:
        self._atomic = atomic
        self._p = params
        scene.set_up_direction("+z")
        scene.configure_default_lights(cast_shadow=False)  # shadows double the render cost
        scene.add_grid(
            "/ground",
            width=3.0,
            height=2.0,
            plane="xy",
            cell_size=0.1,
            section_size=0.5,
            position=(0.3, 0.0, g.GROUND_Z_M),
        )
        # fixed structure: mast from the ground to the pivot, bracket of the cylinder base
        base = g.base_point(params)
        mast_h = -g.GROUND_Z_M + 0.05
        scene.add_box(
            "/mast",
            dimensions=(0.10, 0.14, mast_h),
            color=STEEL_RGB,
            position=(-0.06, 0.0, g.GROUND_Z_M + mast_h / 2.0),
        )
        scene.add_cylinder(
            "/pivot",
            radius=0.035,
            height=0.18,
            color=(60, 60, 60),
            wxyz=g.about_x_wxyz(math.pi / 2.0),
        )
        scene.add_cylinder(
            "/base_pin",
            radius=0.025,
            height=0.16,
            color=(60, 60, 60),
            position=base,
            wxyz=g.about_x_wxyz(math.pi / 2.0),
        )
        # the boom (rotates with q about the pivot) and everything fixed to it
        self.boom = scene.add_frame("/boom", show_axes=False)
        scene.add_box(
            "/boom/link",
            dimensions=(g.BOOM_LENGTH_M, 0.07, 0.10),
            color=BOOM_RGB,
            position=(g.BOOM_LENGTH_M / 2.0, 0.0, 0.0),
        )
        centre, wxyz, length = g.stick_placement(params)
        scene.add_box(
            "/boom/stick",
            dimensions=(length, 0.06, 0.07),
            color=BOOM_RGB,
            position=centre,
            wxyz=wxyz,
        )
        scene.add_cylinder(
            "/boom/rod_pin",
            radius=0.02,
            height=0.14,
            color=(60, 60, 60),
            position=(params.b_m, 0.0, 0.0),
            wxyz=g.about_x_wxyz(math.pi / 2.0),
        )
        tip = g.tip_in_boom_frame(params)
        self.payload = scene.add_icosphere(
            "/boom/payload",
            radius=1.0,
            color=(110, 110, 120),
            position=tip,
            visible=False,
        )
        # in the world frame, not the boom's: it stays just below the sphere at every angle
        self.payload_label = scene.add_label("/payload_label", text="", visible=False)
        # the desired angle q_d as a thin translucent ghost of the boom line
        self.reference = scene.add_frame("/reference", show_axes=False)
        scene.add_box(
            "/reference/line",
            dimensions=(g.BOOM_LENGTH_M, 0.01, 0.012),
            color=REFERENCE_RGB,
            opacity=0.6,
            position=(g.BOOM_LENGTH_M / 2.0, 0.09, 0.0),
        )
        # the cylinder: barrel fixed at the base, rod sliding out with x(q)
        self.cylinder = scene.add_frame("/cylinder", show_axes=False, position=base)
        scene.add_cylinder(
            "/cylinder/barrel",
            radius=g.BARREL_RADIUS_M,
            height=g.BARREL_LENGTH_M,
            color=(70, 90, 120),
            position=(0.0, 0.0, g.BARREL_LENGTH_M / 2.0),
        )
        self.rod = scene.add_cylinder(
            "/cylinder/rod",
            radius=g.ROD_RADIUS_M,
            height=g.ROD_LENGTH_M,
            color=ROD_RGB,
            position=(0.0, 0.0, g.ROD_LENGTH_M / 2.0),
        )
        # the manifold with its five cartridge valves, the pump and the tank
        scene.add_box(
            "/manifold",
            dimensions=g.MANIFOLD_SIZE,
            color=(120, 120, 130),
            position=g.MANIFOLD_CENTRE,
        )
        self.valves = []
        for i, pos in enumerate(g.valve_positions()):
            self.valves.append(
                scene.add_cylinder(
                    f"/valves/v{i + 1}",
                    radius=g.VALVE_RADIUS_M,
                    height=g.VALVE_HEIGHT_M,
                    color=g.CLOSED_RGB,
                    position=pos,
                )
            )
            scene.add_label(
                f"/valves/v{i + 1}_label",
                text=str(i + 1),
                position=(pos[0], pos[1], pos[2] + 0.07),
                font_screen_scale=0.7,
            )
        pump = g.PUMP_CENTRE
        tank = g.TANK_CENTRE
        scene.add_box("/pump", dimensions=(0.14, 0.14, 0.2), color=(178, 24, 43), position=pump)
        scene.add_label("/pump_label", text="pump P_s", position=(pump[0], 0.0, pump[2] - 0.16))
        scene.add_box("/tank", dimensions=(0.18, 0.16, 0.16), color=(33, 102, 172), position=tank)
        scene.add_label("/tank_label", text="tank", position=(tank[0], 0.0, tank[2] + 0.13))
        mx = g.MANIFOLD_CENTRE[0] - g.MANIFOLD_SIZE[0] / 2.0
        scene.add_spline_catmull_rom(
            "/lines/supply",
            points=_pts(
                [pump, (mx - 0.15, 0.0, pump[2] + 0.05), (mx, -0.03, g.MANIFOLD_CENTRE[2])]
            ),
            thickness=0.016,
            color=g.HIGH_P_RGB,
        )
        scene.add_spline_catmull_rom(
            "/lines/tank",
            points=_pts([tank, (mx - 0.12, 0.0, tank[2] + 0.02), (mx, 0.03, g.MANIFOLD_CENTRE[2])]),
            thickness=0.016,
            color=g.LOW_P_RGB,
        )
        pose = g.boom_pose(params, 0.0)
        port_a, port_b = g.manifold_ports()
        self.head_hose = scene.add_spline_catmull_rom(
            "/lines/head_hose",
            points=_pts(g.hose_points(port_a, pose.head_port)),
            thickness=0.014,
            color=g.MID_P_RGB,
        )
        self.rod_hose = scene.add_spline_catmull_rom(
            "/lines/rod_hose",
            points=_pts(g.hose_points(port_b, pose.rod_port)),
            thickness=0.014,
            color=g.MID_P_RGB,
        )
        self.p1_label = scene.add_label("/lines/p1_label", text="P1", position=pose.head_port)
        self.p2_label = scene.add_label("/lines/p2_label", text="P2", position=pose.rod_port)
        self._payload_kg = -1.0
        self._payload_r = 0.0
        self._tip = g.boom_pose(params, 0.0).tip
        self.show({"q_rad": 0.0, "qd_rad": 0.0}, payload_kg=0.0)
        self.show_labels({})

    def set_payload(self, payload_kg: float) -> None:
        """Show a steel sphere of the payload's mass at the tip (hidden at 0 kg)."""
        if payload_kg == self._payload_kg:
            return
        self._payload_kg = payload_kg
        r = g.payload_radius_m(payload_kg)
        self._payload_r = r
        self.payload.visible = r > 0.0
        self.payload_label.visible = r > 0.0
        if r > 0.0:
            self.payload.scale = r
            self.payload_label.text = f"{payload_kg:g} kg"
        self.payload_label.position = g.payload_label_position(self._tip, r)

    def show(self, v: Mapping[str, float], *, payload_kg: float) -> None:
        """Move and colour everything for one sample ``v`` (series names, SI units)."""
        q = v.get("q_rad", 0.0)
        if not math.isfinite(q):
            return
        pose = g.boom_pose(self._p, q)
        ps = self._p.p_supply_pa
        port_a, port_b = g.manifold_ports()
        with self._atomic():
            self._tip = pose.tip
            self.set_payload(payload_kg)
            self.payload_label.position = g.payload_label_position(pose.tip, self._payload_r)
            self.boom.wxyz = pose.boom_wxyz
            qd = v.get("qd_rad", q)
            self.reference.wxyz = g.boom_wxyz(qd if math.isfinite(qd) else q)
            self.cylinder.wxyz = pose.cylinder_wxyz
            self.rod.position = (0.0, 0.0, pose.rod_offset_m)
            self.head_hose.points = _pts(g.hose_points(port_a, pose.head_port))
            self.rod_hose.points = _pts(g.hose_points(port_b, pose.rod_port))
            p1, p2 = v.get("p1_pa", math.nan), v.get("p2_pa", math.nan)
            self.head_hose.color = g.pressure_rgb(p1, ps)
            self.rod_hose.color = g.pressure_rgb(p2, ps)
            self.p1_label.position = pose.head_port
            self.p2_label.position = pose.rod_port
            for i, handle in enumerate(self.valves):
                handle.color = g.opening_rgb(v.get(f"u{i + 1}_pct", 0.0))

    def show_labels(self, v: Mapping[str, float]) -> None:
        """Pressure readouts at the ports (sent only when their text changes)."""
        for label, text in (
            (self.p1_label, _bar("P1", v.get("p1_pa", math.nan))),
            (self.p2_label, _bar("P2", v.get("p2_pa", math.nan))),
        ):
            if label.text != text:
                label.text = text

    def state(self) -> dict[str, Any]:
        """Current handle state (what the browser is told), for the status endpoint."""
        return {
            "boom_wxyz": [float(c) for c in self.boom.wxyz],
            "rod_position": [float(c) for c in self.rod.position],
            "cylinder_wxyz": [float(c) for c in self.cylinder.wxyz],
            "payload_visible": bool(self.payload.visible),
            "payload_position": [float(c) for c in self._tip],
            "payload_radius_m": float(self._payload_r),
            "payload_label_position": [float(c) for c in self.payload_label.position],
            "valve_rgb": [[int(c) for c in h.color] for h in self.valves],
            "hose_rgb": {
                "head": [int(c) for c in self.head_hose.color],
                "rod": [int(c) for c in self.rod_hose.color],
            },
        }


def _bar(name: str, p_pa: float) -> str:
    return f"{name} {p_pa / 1e5:.1f} bar" if math.isfinite(p_pa) else name
