"""The per-frame ground-truth record (field names are public: see DESIGN.md)."""

from __future__ import annotations

from typing import Any

from twin.render import LaparoscopeFrame
from twin.sim import Twin
from twin.transforms import apply_T, inv_T
from twin.ultrasound.probe import UltrasoundFrame


def ground_truth(twin: Twin, frame: LaparoscopeFrame) -> dict[str, Any]:
    """GT of the current state for a frame rendered from it.

    Returns:
        A mapping with the DESIGN.md GT fields that the laparoscope scene defines:
        `K`, `dist`, `T_cam_head`, `T_cam_shaft`, `levers`, `mask_head`,
        `mask_shaft`, `depth`, `contact`, `contact_force`, `liver_vertices_cam`,
        `tumours_cam`, plus `time`, `T_world_cam`, `probe_joints` and
        `vessels_cam`. Ultrasound fields are added by the ultrasound module.
    """
    intr = twin.config.intrinsics
    T_cam_world = inv_T(twin.T_world_cam())
    contact, force, _ = twin.contact()
    return {
        "time": twin.time,
        "K": intr.K,
        "dist": intr.dist.copy(),
        "T_world_cam": twin.T_world_cam(),
        "T_cam_head": twin.T_cam_head(),
        "T_cam_shaft": twin.T_cam_shaft(),
        "levers": twin.levers(),
        "probe_joints": twin.probe_joints(),
        "mask_head": frame.mask_head,
        "mask_shaft": frame.mask_shaft,
        "depth": frame.depth,
        "contact": contact,
        "contact_force": force,
        "liver_vertices_cam": apply_T(T_cam_world, twin.liver_surface_world()),
        "tumours_cam": [apply_T(T_cam_world, t) for t in twin.tumours_world()],
        "vessels_cam": [apply_T(T_cam_world, v) for v in twin.vessels_world()],
    }



def ultrasound_ground_truth(us_frame: UltrasoundFrame) -> dict[str, Any]:
    """The DESIGN.md ultrasound GT fields of one `twin.ultrasound.UltrasoundFrame`.

    Returns:
        `T_head_us` (4, 4), `us_scale` (2,) m/px, `us_labels` (h, w) uint8,
        `us_tumour_mask` (h, w) bool and `coupled` bool; merge it into `ground_truth`.
    """
    return {
        "T_head_us": us_frame.T_head_us.copy(),
        "us_scale": us_frame.scale.copy(),
        "us_labels": us_frame.labels,
        "us_tumour_mask": us_frame.tumour_mask,
        "coupled": bool(us_frame.coupled),
    }
