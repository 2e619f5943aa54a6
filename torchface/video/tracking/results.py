"""What tracking returns: chunks of frames, a whole sequence, and the facts of one run."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from torchface.video.fitting.smoothing import jitter
from torchface.video.landmarks.schemes import EYE_CORNERS

__all__ = ["TrackChunk", "TrackInfo", "TrackResult"]


@dataclass
class TrackInfo:
    """The facts of one tracking run, known before its first chunk.

    Attributes:
        fps: frames per second; length: the source's frame count (a video's may be approximate;
            0 when unknown); image_size: ``(W, H)`` pixels.
        scheme: landmark scheme fitted (``"ibug68"``, ``"mediapipe468"``, ``"mediapipe478"``).
        camera: ``(3, 3)`` intrinsics used (:mod:`torchface.geometry.camera`).
        focal_source: where the focal length came from: ``"given"``, ``"file"`` (the
            landmark file's intrinsics), ``"estimated"`` (from the sequence), ``"prior"``
            (the sequence does not constrain it: the field-of-view prior) or ``"default"``.
        neutral: ``(K, 3)`` the person's neutral landmarks (rig frame, rig units).
        neutral_frames: the frames the neutral was estimated from (``None``: given).
        neutral_activation: those frames' mean summed weights against the rig's neutral
            (large: the clip may hold no neutral face); margin: the smoother's look-ahead, frames.
        solver: the :class:`~torchface.video.fitting.solver.SequenceSolver` (camera, points).
        readout: whether the learned read-out (:mod:`torchface.video.fitting.readout`) gave the
            weights: ``"on"``, or ``"off"`` / ``"off: <why>"``.
        readout_reference: the person's neutral in the read-out's terms
            (:class:`~torchface.video.fitting.readout.ReadoutReference`; ``None`` when off).
        rotation: where the head rotation came from: ``"fused"`` (the fit's and the network's
            3D points', :mod:`~torchface.video.fitting.orientation`), ``"fit"``, ``"fit: <why>"``.
        rotation_offset: ``(3, 3)`` float64, the fused rotation's offset (``None`` when off).
        calibration: the run's :class:`~torchface.video.tracking.calibration.Calibration`
            (what ``track_state.npz`` holds; pass it to another run as ``calibration=``).
        frame_source: the :class:`~torchface.video.landmarks.sources.FrameSource` for image sources.
    """

    fps: float
    image_size: tuple
    scheme: str
    camera: Tensor
    length: int = 0
    focal_source: str = "default"
    margin: int = 0
    neutral: Tensor | None = None
    neutral_frames: Tensor | None = None
    neutral_activation: float = float("nan")
    solver: object = None
    frame_source: object = None
    readout: str = "off"
    readout_reference: object = None
    rotation: str = "fit"
    rotation_offset: Tensor | None = None
    calibration: object = None

    def as_dict(self) -> dict:
        """The fields as a dict (the keys the ``info=`` dict of :func:`track_iter` gets)."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class TrackChunk:
    """Consecutive frames of a tracked sequence (what :func:`track_iter` yields).

    Attributes:
        frames: ``(B,)`` int64 frame indices; times: ``(B,)`` seconds.
        weights: ``(B, N)``; pose: ``(B, 6)`` (``rx, ry, rz`` axis-angle rad, ``tx, ty, tz``
            rig units, :mod:`torchface.video.fitting.lift` convention); face_found: ``(B,)`` bool.
        landmarks: ``(B, P, D)`` observed landmarks of the scheme (pixels, ``D`` 2 or 3;
            NaN without a face).
        fitted: ``(B, K, 2)`` the fitted face's landmark vertices projected (pixels), for the
            ``K`` scheme points that have a rig vertex.
        residual_px: ``(B,)`` mean distance between fitted and observed landmarks, pixels
            (NaN without a face).
        rms: ``(B,)`` eq (10) between the fitted landmark vertices and the lifted sketch,
            rig units (NaN without a face).
    """

    frames: Tensor
    times: Tensor
    weights: Tensor
    pose: Tensor
    face_found: Tensor
    landmarks: Tensor
    fitted: Tensor
    residual_px: Tensor
    rms: Tensor

    def __len__(self) -> int:
        return int(self.frames.shape[0])


@dataclass
class TrackResult(TrackChunk):
    """A tracked sequence (:func:`track`): the fields of :class:`TrackChunk` for all ``T``
    frames, plus:

    Attributes:
        names: the rig's shape names (columns of ``weights``).
        fps: frames per second; image_size: ``(W, H)``; scheme: landmark scheme.
        camera: ``(3, 3)`` intrinsics used.
        point_ids, vertex_ids: ``(K,)`` the scheme points used and their rig vertices.
        neutral: ``(K, 3)`` the person's neutral landmarks (rig frame, rig units).
        info: the run's :class:`TrackInfo`.
    """

    names: list = field(default_factory=list)
    fps: float = 30.0
    image_size: tuple = (0, 0)
    scheme: str = "ibug68"
    camera: Tensor | None = None
    point_ids: Tensor | None = None
    vertex_ids: Tensor | None = None
    neutral: Tensor | None = None
    info: TrackInfo | None = None

    def inter_ocular(self) -> Tensor:
        """``(T,)`` observed outer-eye-corner distance per frame, pixels (NaN without a face)."""
        a, b = EYE_CORNERS[self.scheme]
        return (self.landmarks[:, a, :2] - self.landmarks[:, b, :2]).norm(dim=-1)

    def reprojection_error(self, normalised: bool = True) -> float:
        """Mean landmark reprojection error of the fitted face over face frames (pixels, or
        divided by each frame's inter-ocular distance)."""
        ok = self.face_found
        if not bool(ok.any()):
            return float("nan")
        e = self.residual_px[ok]
        if normalised:
            e = e / self.inter_ocular()[ok]
        return float(e.nanmean())

    def jitter(self) -> float:
        """Mean absolute second difference of the weights over face frames (:func:`jitter`)."""
        return jitter(self.weights, self.face_found)

    def drive(self, avatar, mode: str = "auto") -> Tensor:
        """The avatar's weights ``(T, M)`` (its shape order, on the weights' device and
        dtype), driven from these weights (:mod:`torchface.retarget.drive`), as
        ``torchface track --rig AVATAR`` writes them.

        Args:
            avatar: a :class:`~torchface.core.rig.BlendshapeRig`, a spec
                :func:`~torchface.io.rigs.load_rig` reads, or an
                :class:`~torchface.retarget.drive.AvatarDriver` already planned.
            mode: ``"auto"``, ``"names"``, ``"facs"`` or ``"transfer"`` (for a rig).

        Raises:
            ValueError: the driver was planned for another tracking rig; what
                :func:`~torchface.retarget.drive.plan_drive` raises.
        """
        from torchface.retarget.drive import AvatarDriver, plan_drive

        driver = avatar
        if not isinstance(avatar, AvatarDriver):
            from torchface.video.tracking.tracker import as_rig

            driver = plan_drive(self.info.solver.rig, as_rig(avatar), mode)
        if driver.source_names != list(self.names):
            raise ValueError("the driver was planned for another tracking rig (its source "
                             "shape names differ from this result's)")
        return driver.to(self.weights.device)(self.weights)

    @classmethod
    def from_chunks(cls, chunks, **meta) -> TrackResult:
        chunks = list(chunks)
        fields_ = ("frames", "times", "weights", "pose", "face_found", "landmarks", "fitted",
                   "residual_px", "rms")
        if not chunks:
            raise ValueError("no frames were tracked")
        data = {k: torch.cat([getattr(c, k) for c in chunks]) for k in fields_}
        return cls(**data, **meta)
