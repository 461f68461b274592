"""The 3D view's scene nodes: palm, three finger chains and the object, built once and then
posed from a sample (transforms, scales and colours only; viser sends nothing for unchanged
values)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import viser

from controller.plant.contact import CONTACT_KINDS
from server.view.kinematics import (
    BLUE,
    FINGERS,
    HandGeometry,
    finger_base_pose,
    grip_color,
    joint_wxyz,
    squeeze_scale,
)

_FINGER_RGB = (200, 200, 210)
_KNUCKLE_RGB = (120, 120, 135)
_PALM_RGB = (90, 95, 110)

DRAWN_OBJECTS = tuple(kind for kind in CONTACT_KINDS if kind != "none")
"""Object kinds with a node (``none`` hides every object)."""


@dataclass
class SceneNodes:
    """Handles of the nodes :meth:`pose` touches (everything else is static)."""

    bases: list[viser.FrameHandle]
    joints: list[tuple[viser.FrameHandle, viser.FrameHandle, viser.FrameHandle]]
    objects: dict[str, viser.IcosphereHandle]
    contact_rad: float = field(default=math.nan)

    @classmethod
    def build(cls, scene: viser.SceneApi, geo: HandGeometry) -> SceneNodes:
        """Create every node once (at start)."""
        scene.add_grid("/grid", width=0.4, height=0.4, cell_size=0.02, position=(0, 0, -0.02))
        span = 2.6 * geo.palm_radius_m
        scene.add_box(
            "/hand/palm", color=_PALM_RGB, dimensions=(span, span, 0.02), position=(0.0, 0.0, -0.01)
        )
        width = geo.phalanx_width_m
        bases: list[viser.FrameHandle] = []
        joints: list[tuple[viser.FrameHandle, viser.FrameHandle, viser.FrameHandle]] = []
        open_wxyz = joint_wxyz(geo, 0.0)
        for i in range(FINGERS):
            base = f"/hand/finger{i}"
            wxyz, position = finger_base_pose(geo, i)
            bases.append(scene.add_frame(base, show_axes=False, wxyz=wxyz, position=position))
            chain: list[viser.FrameHandle] = []
            parent = base
            offset = 0.0
            for k, length in enumerate(geo.phalanx_lengths_m):
                name = f"{parent}/j{k + 1}"
                chain.append(
                    scene.add_frame(
                        name, show_axes=False, wxyz=open_wxyz[k], position=(0, 0, offset)
                    )
                )
                scene.add_icosphere(
                    f"{name}/knuckle", radius=0.6 * width, color=_KNUCKLE_RGB, subdivisions=2
                )
                scene.add_box(
                    f"{name}/phalanx",
                    color=_FINGER_RGB,
                    dimensions=(width, width, length),
                    position=(0.0, 0.0, 0.5 * length),
                )
                parent, offset = name, length
            joints.append((chain[0], chain[1], chain[2]))
        size0, z0 = geo.pad_rz_m(0.5 * geo.theta_max_rad)
        # A faceted ball reads as a soft sponge, a smooth one as a rigid object.
        faceted = {"sponge": True, "rigid": False}
        objects = {
            kind: scene.add_icosphere(
                f"/object/{kind}",
                radius=1.0,
                color=BLUE,
                subdivisions=2 if faceted[kind] else 3,
                flat_shading=faceted[kind],
                scale=(size0, size0, size0),
                position=(0.0, 0.0, z0),
                visible=False,
            )
            for kind in DRAWN_OBJECTS
        }
        return cls(bases=bases, joints=joints, objects=objects)

    def pose(
        self,
        geo: HandGeometry,
        *,
        theta_rad: float,
        grip_nmm: float,
        object_kind: str,
        contact_rad: float,
        full_scale_nmm: float,
    ) -> None:
        """Joints from ``theta_rad`` (unchanged when NaN); the object of ``object_kind``
        shown, sized from ``contact_rad``, squeezed and coloured from the grip."""
        if math.isfinite(theta_rad):
            w1, w2, w3 = joint_wxyz(geo, theta_rad)
            for j1, j2, j3 in self.joints:
                j1.wxyz = w1
                j2.wxyz = w2
                j3.wxyz = w3
        for name, handle in self.objects.items():
            handle.visible = name == object_kind
        node = self.objects.get(object_kind)
        if node is None or not math.isfinite(contact_rad):
            return
        contact = min(max(contact_rad, 0.0), geo.theta_max_rad)
        if contact != self.contact_rad:
            # The object is as big as the pads' ring at first contact; recomputed only when
            # the object changes, not every frame.
            for handle in self.objects.values():
                handle.position = (0.0, 0.0, geo.pad_rz_m(contact)[1])
            self.contact_rad = contact
        size_m, centre_z_m = geo.pad_rz_m(contact)
        size_m = max(size_m, 1e-3)
        # A large object (early contact) is drawn as an ellipsoid that stops short of the palm.
        half_height_m = max(min(size_m, 0.95 * centre_z_m), 1e-3)
        theta = theta_rad
        squeeze = squeeze_scale(geo, theta, contact) if math.isfinite(theta) else 1.0
        node.scale = (size_m * squeeze, size_m * squeeze, half_height_m)
        node.color = grip_color(grip_nmm, full_scale_nmm)
