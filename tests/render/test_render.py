"""The software renderer: coverage, depth order, cameras, batching, compositing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchface.geometry.camera import OrthographicCamera, PinholeCamera, fit_camera
from torchface.render.raster import draw_points, overlay, rasterize, render_mesh

QUAD = torch.tensor([[0, 1, 2], [0, 2, 3]])


def _square(z, half=1.0, dx=0.0):
    return torch.tensor([[-half + dx, -half, z], [half + dx, -half, z], [half + dx, half, z],
                         [-half + dx, half, z]])


def test_triangle_covers_expected_area():
    v = torch.tensor([[-1.0, -1, 0], [1, -1, 0], [-1, 1, 0]])
    cam = OrthographicCamera(scale=32.0)
    img, mask = render_mesh(v, torch.tensor([[0, 1, 2]]), image_size=64, camera=cam,
                            return_mask=True)
    assert img.shape == (64, 64, 3) and img.dtype == torch.uint8
    assert abs(int(mask.sum()) - 64 * 64 / 2) < 80  # half the image
    assert mask[60, 2] and not mask[2, 60]  # lower-left triangle (v down)


def test_depth_order_nearest_wins():
    near = _square(1.0, 0.5)  # +z is towards the viewer
    far = _square(0.0, 1.0)
    v = torch.cat([far, near])
    f = torch.cat([QUAD, QUAD + 4])
    cam = OrthographicCamera(scale=20.0)
    fr = rasterize(cam.screen(v, 64), f, 64)
    assert fr.face_ids[0, 32, 32] >= 2  # the near square
    assert fr.face_ids[0, 32, 12] in (0, 1)  # only the far one there
    # same result with the faces listed the other way round
    fr2 = rasterize(cam.screen(v, 64), torch.cat([QUAD + 4, QUAD]), 64)
    assert fr2.face_ids[0, 32, 32] < 2
    # pinhole: the nearer square (z = 1, camera at z = 10) wins too
    pc = PinholeCamera(focal=80.0, translation=(0.0, 0.0, -10.0))
    fr3 = rasterize(pc.screen(v, 64), f, 64, perspective=True)
    assert fr3.face_ids[0, 32, 32] >= 2
    assert (fr3.depth[0, 32, 32] - 9.0).abs() < 1e-4


def test_color_background_batch_and_overlay():
    v = torch.stack([_square(0.0), _square(0.0, dx=0.5)])
    img = render_mesh(v, QUAD, image_size=(40, 48), color=(1.0, 0.0, 0.0), background=(0, 0, 1))
    assert img.shape == (2, 48, 40, 3)
    assert img[0, 0, 0].tolist() == [0, 0, 255]  # corner: background
    c = img[0, 24, 20]
    assert c[0] > c[1] + 100 and c[0] > c[2] + 100  # lit red (plus a little specular)
    frame = np.full((48, 40, 3), 30, np.uint8)
    ren, mask = render_mesh(v[0], QUAD, image_size=(40, 48), background=frame, return_mask=True)
    assert (ren.numpy()[~mask.numpy()] == 30).all()
    out = overlay(frame, ren.numpy(), mask.numpy(), alpha=0.5)
    assert isinstance(out, np.ndarray) and out.shape == frame.shape
    dots = draw_points(frame, [[5, 5]], radius=1)
    assert (dots[5, 5] == [255, 40, 40]).all() and (frame[5, 5] == 30).all()


def test_builtin_face_render_and_errors():
    from torchface.builtin import builtin_vertex_colors, load_builtin_rig

    rig = load_builtin_rig()
    cam = fit_camera(rig.neutral, 128)
    img, mask = render_mesh(rig.neutral, rig.faces, image_size=128, camera=cam,
                            color=builtin_vertex_colors(), return_mask=True)
    assert 0.3 < mask.float().mean() < 0.9
    assert img[mask].float().std() > 10  # shaded, not flat
    with pytest.raises(ValueError, match="vertices"):
        render_mesh(torch.zeros(5), QUAD)
    with pytest.raises(ValueError, match="faces"):
        render_mesh(torch.zeros(3, 3), QUAD)
