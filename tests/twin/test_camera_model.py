"""Any intrinsics and distortion render consistently: off-centre principal point,
fx != fy, tangential distortion, circular field of view."""

from __future__ import annotations

import numpy as np
import pytest

from algorithms.metrics import silhouette_iou
from algorithms.spherocylinder import silhouette_mask
from twin.camera import CameraIntrinsics, make_canvas
from twin.config import SceneConfig
from twin.render import LaparoscopeRenderer
from twin.sim import ProbeCommand, Twin

INTR = CameraIntrinsics(width=400, height=300, fx=380.0, fy=400.0, cx=214.3, cy=139.2,
                        dist=np.array([-0.12, 0.03, 0.002, -0.0015, 0.0]))


@pytest.fixture(scope="module")
def odd_twin() -> Twin:
    return Twin(config=SceneConfig(intrinsics=INTR, fov_mask_radius=0.9))


@pytest.mark.parametrize(
    "cmd",
    [
        ProbeCommand(pivot_y=0.15, insertion=0.16),
        ProbeCommand(pivot_x=-0.08, pivot_y=0.2, insertion=0.17, roll=1.0, lever_l1=0.6),
        ProbeCommand(pivot_x=-0.03, pivot_y=0.2, insertion=0.16, lever_l1=-0.5, lever_l2=0.4),
    ],
)
def test_head_mask_matches_analytic_silhouette_for_odd_intrinsics(odd_twin, cmd):
    odd_twin.set_probe(cmd, teleport=True)
    T = odd_twin.T_cam_head()
    probe = odd_twin.config.probe
    analytic = silhouette_mask(T[:3, 3], T[:3, 2], probe.radius, probe.head_length, INTR.K,
                               INTR.dist, (INTR.width, INTR.height))
    with LaparoscopeRenderer(odd_twin, show_shaft=False) as r:
        rendered = r.render_masks_depth()[0]
    fov = r.fov_mask
    analytic &= fov
    assert analytic.sum() > 300
    assert silhouette_iou(rendered, analytic) >= 0.95


def test_circular_field_of_view_blanks_the_corners(odd_twin):
    with LaparoscopeRenderer(odd_twin) as r:
        frame = r.render()
    corners = (0, 0), (0, -1), (-1, 0), (-1, -1)
    for v, u in corners:
        assert not frame.rgb[v, u].any()
        assert np.isinf(frame.depth[v, u])
    centre = frame.rgb[INTR.height // 2 - 5 : INTR.height // 2 + 5, INTR.width // 2 - 5 :
                       INTR.width // 2 + 5]
    assert centre.mean() > 10


def test_canvas_covers_every_distorted_pixel():
    canvas = make_canvas(INTR)
    assert canvas.map_x.min() >= 0 and canvas.map_y.min() >= 0
    assert canvas.map_x.max() <= canvas.width - 1 and canvas.map_y.max() <= canvas.height - 1
    # The map is the inverse of OpenCV's projection: distorting the canvas point of a
    # pixel gives the pixel back.
    v, u = np.mgrid[0 : INTR.height : 37, 0 : INTR.width : 41]
    ideal = np.column_stack([canvas.map_x[v, u].ravel() - (canvas.cx - INTR.cx),
                             canvas.map_y[v, u].ravel() - (canvas.cy - INTR.cy)])
    rays = np.column_stack([(ideal[:, 0] - INTR.cx) / INTR.fx, (ideal[:, 1] - INTR.cy) / INTR.fy,
                            np.ones(len(ideal))])
    np.testing.assert_allclose(INTR.project(rays), np.column_stack([u.ravel(), v.ravel()]),
                               atol=1e-4)  # float32 maps


@pytest.mark.parametrize(
    "kwargs",
    [dict(fx=-1.0), dict(width=4), dict(cx=np.nan), dict(dist=np.zeros(4))],
)
def test_bad_intrinsics_are_refused(kwargs):
    with pytest.raises(ValueError):
        CameraIntrinsics(**kwargs)


def test_too_strong_distortion_is_refused():
    with pytest.raises(ValueError, match="distortion"):
        make_canvas(CameraIntrinsics(dist=np.array([-2.0, 0.0, 0.0, 0.0, 0.0])))
