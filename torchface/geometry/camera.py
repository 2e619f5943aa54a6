r"""The package's one camera: image size, intrinsics, rotations, pose, projection.

Every part of torchface that sees a face through a camera (the video tracker's lifting and
pose, the renderer, the preview, the synthetic known-truth makers, the glTF export) uses the
conventions and the functions of this module, and only these:

* **Image size** is ``(W, H)`` in pixels, width first (as OpenCV's ``cv2.resize`` and
  ``cv2.VideoWriter`` and :attr:`torchface.video.TrackResult.image_size`); an ``int`` means a
  square image. Image *arrays* are ``(H, W, 3)``, row 0 at the top.
* **Pixels** ``(u, v)``: ``u`` is the column (to the right), ``v`` the row (down); pixel
  ``(i, j)`` covers ``[i, i + 1) x [j, j + 1)``, so its centre is at ``+0.5`` and the image
  centre at ``(W/2, H/2)``.
* **Camera frame**: OpenGL / glTF style, ``x`` right, ``y`` up, the camera at the origin
  looking down ``-z``; the **depth** of a point is ``-z`` (positive in front of the camera).
  The rig's frame has the same axes (``y`` up, the face looking ``+z``), so the identity
  rotation is a face looking straight into the camera and a pose can be put on a glTF node as
  it is.
* **Pose** ``(..., 6)``: ``(rx, ry, rz, tx, ty, tz)``, an axis-angle rotation (radians) and a
  translation (rig units) with ``X_cam = R X_rig + t``; a face in front of the camera has
  ``tz < 0``. Where a rotation matrix is at hand a pose may also be given as ``(..., 3, 4)``
  ``[R | t]``.
* **Intrinsics** ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels
  (:func:`camera_matrix`); the default focal length is ``max(W, H)`` (a horizontal field of
  view of about 53 degrees for a landscape frame, the usual guess for webcams and phones).
* **Projection** (:func:`project`, the only one): ``u = cx + fx x / d``,
  ``v = cy - fy y / d`` with ``d = -z``.

Rotations go through kornia (exact and differentiable at 0 and at pi); quaternions are in
glTF order ``(x, y, z, w)``. The renderer's two cameras are here too:
:class:`PinholeCamera` (``K`` and a pose, in the convention above) and
:class:`OrthographicCamera` (a front view for figures and the preview's rig panel, framed by
:func:`fit_camera`). Both map points to *screen* coordinates ``(u, v, depth)``.

Example:
    >>> K = camera_matrix((640, 480))
    >>> project(torch.zeros(1, 3), torch.tensor([0., 0, 0, 0, 0, -50]), K)
    tensor([[320., 240.]])
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from kornia.geometry import conversions as _kc
from torch import Tensor

__all__ = [
    "as_image_size",
    "camera_matrix",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "quaternion_from_axis_angle",
    "transform_points",
    "normalize_pixels",
    "project",
    "PinholeCamera",
    "OrthographicCamera",
    "fit_camera",
]


# --------------------------------------------------------------------------------------------
# image size and intrinsics
# --------------------------------------------------------------------------------------------
def as_image_size(image_size: int | Sequence[int]) -> tuple[int, int]:
    """``(W, H)`` from ``(W, H)`` or an ``int`` (a square image).

    Raises:
        ValueError: not one or two positive sizes.
    """
    if not hasattr(image_size, "__len__"):  # an int (Python or numpy): a square image
        image_size = (image_size, image_size)
    if len(image_size) != 2:
        raise ValueError(f"image_size must be (W, H), got {image_size!r}")
    w, h = (int(s) for s in image_size)
    if w <= 0 or h <= 0:
        raise ValueError(f"image_size must be positive (W, H), got {image_size!r}")
    return w, h


def camera_matrix(image_size: int | Sequence[int], focal=None, *, fov: float | None = None,
                  principal: Sequence[float] | None = None, dtype=None, device=None) -> Tensor:
    """The ``(3, 3)`` pinhole intrinsics of an image.

    Args:
        image_size: ``(W, H)`` in pixels (or an ``int``, square).
        focal: focal length in pixels, one value or ``(fx, fy)``; default ``max(W, H)``
            (about 53 degrees horizontal field of view for a landscape frame).
        fov: instead of ``focal``, the horizontal field of view in degrees
            (``f = W / 2 / tan(fov / 2)``).
        principal: ``(cx, cy)`` in pixels; default the image centre ``(W/2, H/2)``.
        dtype, device: of the result (default float32, CPU).

    Returns:
        ``(3, 3)`` tensor ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.

    Raises:
        ValueError: a non-positive size or focal length, a field of view outside (0, 180),
            both ``focal`` and ``fov``.

    Example:
        >>> camera_matrix((640, 360))[0]
        tensor([640.,   0., 320.])
        >>> float(camera_matrix((640, 360), fov=90.0)[0, 0])
        320.0
    """
    w, h = (float(s) for s in as_image_size(image_size))
    if fov is not None:
        if focal is not None:
            raise ValueError("give focal or fov, not both")
        if not 0.0 < float(fov) < 180.0:
            raise ValueError(f"fov must be in (0, 180) degrees, got {fov}")
        focal = w / 2.0 / math.tan(math.radians(float(fov)) / 2.0)
    if focal is None:
        fx = fy = max(w, h)
    elif isinstance(focal, (tuple, list)):
        fx, fy = (float(f) for f in focal)
    else:
        fx = fy = float(focal)
    if not (fx > 0 and fy > 0):
        raise ValueError(f"focal length must be positive, got {focal}")
    cx, cy = (w / 2.0, h / 2.0) if principal is None else (float(p) for p in principal)
    return torch.tensor(
        [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
        dtype=dtype or torch.float32,
        device=device,
    )


# --------------------------------------------------------------------------------------------
# rotations
# --------------------------------------------------------------------------------------------
def axis_angle_to_matrix(r: Tensor) -> Tensor:
    """Rodrigues' formula: ``(..., 3)`` axis-angle (radians) -> ``(..., 3, 3)`` rotations.

    kornia's ``axis_angle_to_rotation_matrix`` (exact and differentiable at ``r = 0``);
    dtype and device follow ``r``.
    """
    return _kc.axis_angle_to_rotation_matrix(r)


def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """``(..., 3, 3)`` rotations -> ``(..., 3)`` axis-angle with angle in ``[0, pi]``.

    kornia's ``rotation_matrix_to_axis_angle`` (through a unit quaternion: safe at 0 and pi).
    """
    return _kc.rotation_matrix_to_axis_angle(R)


def quaternion_from_axis_angle(r: Tensor) -> Tensor:
    """``(..., 3)`` axis-angle -> ``(..., 4)`` unit quaternions ``(x, y, z, w)`` (glTF order).

    kornia's ``axis_angle_to_quaternion`` gives ``(w, x, y, z)``; glTF wants ``w`` last.
    """
    return _kc.axis_angle_to_quaternion(r).roll(-1, -1)


# --------------------------------------------------------------------------------------------
# pose and projection
# --------------------------------------------------------------------------------------------
def _rotation_translation(pose: Tensor) -> tuple[Tensor, Tensor]:
    """``(..., 6)`` or ``(..., 3, 4)`` -> ``R (..., 3, 3)``, ``t (..., 3)``."""
    if pose.shape[-1] == 6:
        return axis_angle_to_matrix(pose[..., :3]), pose[..., 3:]
    if pose.ndim >= 2 and pose.shape[-2:] == (3, 4):
        return pose[..., :3], pose[..., 3]
    raise ValueError(f"pose must be (..., 6) or (..., 3, 4), got {tuple(pose.shape)}")


def transform_points(points: Tensor, pose: Tensor) -> Tensor:
    """Rig frame -> camera frame: ``X_cam = R X + t``.

    Args:
        points: ``(..., K, 3)`` in the rig frame (broadcast against ``pose``'s batch).
        pose: ``(..., 6)`` ``(rx, ry, rz, tx, ty, tz)`` or ``(..., 3, 4)`` ``[R | t]``.

    Returns:
        ``(..., K, 3)`` camera-frame points (``y`` up, looking down ``-z``), in the dtype and
        on the device of the inputs.

    Raises:
        ValueError: ``pose`` or ``points`` of the wrong shape.
    """
    R, t = _rotation_translation(pose)
    if points.shape[-1] != 3:
        raise ValueError(f"points must be (..., K, 3), got {tuple(points.shape)}")
    return points @ R.transpose(-1, -2) + t[..., None, :]


def normalize_pixels(image_points: Tensor, camera: Tensor) -> Tensor:
    """Pixels ``(..., K, 2)`` (``v`` down) -> normalised camera coordinates ``(x/d, y/d)``
    (``y`` up), the inverse of :func:`project` at a known depth.

    Args:
        image_points: ``(..., K, 2)`` pixels.
        camera: ``(..., 3, 3)`` intrinsics.

    Returns:
        ``(..., K, 2)``, dtype of the inputs.
    """
    x = (image_points[..., 0] - camera[..., 0, 2, None]) / camera[..., 0, 0, None]
    y = -(image_points[..., 1] - camera[..., 1, 2, None]) / camera[..., 1, 1, None]
    return torch.stack([x, y], -1)


def _entry(camera: Tensor, i: int, j: int) -> Tensor:
    """``K[i, j]``: a 0-dim tensor for one ``(3, 3)`` camera (so that it promotes like a
    scalar), ``(..., 1)`` for a batch of cameras."""
    return camera[i, j] if camera.ndim == 2 else camera[..., i, j, None]


def project(points: Tensor, pose: Tensor, camera: Tensor, *, depth: bool = False) -> Tensor:
    """Pinhole projection of rig-frame points into the image: the package's only one.

    Args:
        points: ``(..., K, 3)`` rig-frame points (rig units).
        pose: ``(..., 6)`` head pose or ``(..., 3, 4)`` ``[R | t]`` (broadcast against the
            batch of ``points``).
        camera: ``(3, 3)`` (or ``(..., 3, 3)``) intrinsics (:func:`camera_matrix`).
        depth: also return each point's depth ``-z`` in the camera frame (rig units).

    Returns:
        ``(..., K, 2)`` pixel coordinates ``(u, v)``, ``v`` down; with ``depth``,
        ``(..., K, 3)`` ``(u, v, depth)``. Points at or behind the camera plane are divided by
        a depth of ``1e-9`` (their ``depth`` is returned as it is, ``<= 0``). Dtype and device
        follow the inputs.

    Example:
        >>> K = camera_matrix((640, 480))
        >>> project(torch.zeros(1, 3), torch.tensor([0., 0, 0, 0, 0, -50]), K, depth=True)
        tensor([[320., 240.,  50.]])
    """
    P = transform_points(points, pose)
    z = -P[..., 2]
    d = z.clamp_min(1e-9)
    fx, fy, cx, cy = (_entry(camera, i, j) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    u = cx + fx * P[..., 0] / d
    v = cy - fy * P[..., 1] / d
    return torch.stack([u, v, z] if depth else [u, v], -1)


# --------------------------------------------------------------------------------------------
# the renderer's cameras
# --------------------------------------------------------------------------------------------
@dataclass
class PinholeCamera:
    """A perspective camera in the package's convention (``X_cam = R X + t``, looking down
    ``-z``, ``v`` down in the image).

    Attributes:
        focal: ``fx`` (and ``fy`` if a pair) in pixels.
        rotation: ``(3, 3)`` rig -> camera rotation ``R``; ``None`` is the identity (a face
            looking ``+z`` seen from the front).
        translation: ``(3,)`` ``t`` in rig units (a face in front of the camera has
            ``t_z < 0``).
        principal: ``(cx, cy)`` in pixels; ``None`` for the image centre.
    """

    focal: float | tuple[float, float]
    rotation: Tensor | None = None
    translation: Tensor | tuple[float, float, float] = (0.0, 0.0, -50.0)
    principal: tuple[float, float] | None = None

    @classmethod
    def from_pose(cls, pose: Tensor, camera: Tensor, *, scale: float = 1.0) -> PinholeCamera:
        """The camera that sees the rig posed by ``pose (6,)`` through intrinsics
        ``camera (3, 3)``, for an image resized by ``scale`` (focal and principal point
        scale with it)."""
        K = torch.as_tensor(camera, dtype=torch.float64)
        p = torch.as_tensor(pose, dtype=torch.float64)
        return cls(focal=(float(K[0, 0]) * scale, float(K[1, 1]) * scale),
                   rotation=axis_angle_to_matrix(p[:3]), translation=tuple(p[3:].tolist()),
                   principal=(float(K[0, 2]) * scale, float(K[1, 2]) * scale))

    def matrix(self, image_size, *, dtype=None, device=None) -> Tensor:
        """``(3, 3)`` intrinsics for an image of ``image_size`` ``(W, H)``."""
        return camera_matrix(image_size, self.focal, principal=self.principal, dtype=dtype,
                             device=device)

    def extrinsics(self, *, dtype=None, device=None) -> Tensor:
        """``(3, 4)`` ``[R | t]``."""
        dtype = dtype or torch.float32
        R = torch.eye(3, dtype=dtype, device=device) if self.rotation is None else \
            torch.as_tensor(self.rotation, dtype=dtype, device=device)
        t = torch.as_tensor(self.translation, dtype=dtype, device=device)
        return torch.cat([R, t[:, None]], 1)

    def view(self, points: Tensor) -> Tensor:
        """``(..., V, 3)`` points in the camera frame (the eye at the origin)."""
        return transform_points(points, self.extrinsics(dtype=points.dtype,
                                                        device=points.device))

    def screen(self, points: Tensor, image_size) -> Tensor:
        """``(..., V, 3)`` -> ``(..., V, 3)`` ``(u, v, depth)`` (:func:`project`)."""
        dt, dev = points.dtype, points.device
        return project(points, self.extrinsics(dtype=dt, device=dev),
                       self.matrix(image_size, dtype=dt, device=dev), depth=True)


@dataclass
class OrthographicCamera:
    """Orthographic front view: ``u = W/2 + scale (x - cx)``, ``v = H/2 - scale (y - cy)``,
    depth ``-z``, looking down ``-z`` (after an optional rotation of the world about
    ``center``).

    Attributes:
        scale: pixels per rig unit.
        center: ``(3,)`` world point that lands on the image centre (its ``z`` is ignored
            for the projection but is the pivot of ``rotation``).
        rotation: optional ``(3, 3)`` rotation applied to the world about ``center`` before
            projecting (e.g. a three-quarter view, or a head rotation); ``None`` for the
            frontal view.
    """

    scale: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: Tensor | None = None

    def view(self, points: Tensor) -> Tensor:
        """``(..., V, 3)`` points in view axes (``x`` right, ``y`` up, ``z`` to the viewer):
        the rotation alone (for normals)."""
        if self.rotation is None:
            return points
        return points @ torch.as_tensor(self.rotation, dtype=points.dtype,
                                        device=points.device).T

    def screen(self, points: Tensor, image_size) -> Tensor:
        """``(..., V, 3)`` -> ``(..., V, 3)`` ``(u, v, depth)``, ``image_size`` ``(W, H)``."""
        w, h = as_image_size(image_size)
        if points.shape[-1] != 3:
            raise ValueError(f"points must be (..., 3), got {tuple(points.shape)}")
        c = torch.as_tensor(self.center, dtype=points.dtype, device=points.device)
        p = points
        if self.rotation is not None:
            rot = torch.as_tensor(self.rotation, dtype=points.dtype, device=points.device)
            p = (p - c) @ rot.T + c
        u = w / 2 + self.scale * (p[..., 0] - c[0])
        v = h / 2 - self.scale * (p[..., 1] - c[1])
        return torch.stack([u, v, -p[..., 2]], -1)


def fit_camera(
    vertices: Tensor,
    image_size: int | Sequence[int] = 256,
    *,
    margin: float = 0.06,
    rotation: Tensor | None = None,
) -> OrthographicCamera:
    """An orthographic camera that frames ``vertices`` (all of a batch together).

    Args:
        vertices: ``(V, 3)`` or ``(B, V, 3)``; a batch is framed as one, so an animation
            does not jitter.
        image_size: ``(W, H)`` or an ``int``.
        margin: fraction of the image left free on each side.
        rotation: optional ``(3, 3)`` view rotation (see :class:`OrthographicCamera`).

    Returns:
        :class:`OrthographicCamera`.
    """
    w, h = as_image_size(image_size)
    pts = torch.as_tensor(vertices).detach().reshape(-1, 3).double()
    center = 0.5 * (pts.amin(0) + pts.amax(0))
    if rotation is not None:
        rot = torch.as_tensor(rotation, dtype=pts.dtype)
        pts = (pts - center) @ rot.T + center
    lo, hi = pts.amin(0), pts.amax(0)
    c2 = 0.5 * (lo + hi)
    ext = (hi - lo).clamp_min(1e-9)
    usable = 1.0 - 2.0 * margin
    scale = min(w * usable / float(ext[0]), h * usable / float(ext[1]))
    # the pivot stays the unrotated centre; shift so the rotated box lands in the middle
    return OrthographicCamera(
        scale=scale,
        center=(float(c2[0]), float(c2[1]), float(center[2])),
        rotation=rotation,
    )
