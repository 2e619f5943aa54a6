"""Several faces: find every face in a frame, keep each one's id across frames, choose one.

* :func:`detect_faces`: BlazeFace on the whole frame and on four overlapping quarter tiles.
  The short-range detector sees a 128 x 128 letterboxed copy of the frame, so a group photo's
  small faces fall below its threshold on the whole frame (docs/tracking.md, "Measurements and
  history"); on quarters each face is twice as large. Duplicates are merged by IoU.
* :class:`MultiFaceTracker`: the face mesh per face, each face's crop following its own
  previous landmarks (as :class:`~torchface.video.landmarks.detector.FaceTracker` does for one
  face); the detector runs again every ``detect_every`` frames and whenever a face is lost, and a
  detection that overlaps a tracked face (IoU of the boxes above ``iou_match``) is that face.
  A new face gets the next id; ids of the first frame go left to right. Faces that drift onto
  one another are merged (the older id stays).
* :class:`SelectedFaceTracker`: the ``process(image) -> face | None`` interface of
  ``FaceTracker`` for one chosen face: ``"largest"`` (the largest box when the face is
  detected) or an id ``N`` of :class:`MultiFaceTracker`. It counts the faces it saw
  (``max_faces``), so a caller can say that others were left out.
* :func:`face_tracks`: the whole source once, every face's 468 landmarks per frame as
  :class:`~torchface.video.landmarks.files.LandmarkTrack` objects (what
  :func:`torchface.video.tracking.tracker.track` takes), and the boxes.

Example:
    >>> tracks, boxes = face_tracks("multi_face.jpg")      # doctest: +SKIP
    >>> sorted(tracks)                                      # doctest: +SKIP
    [0, 1, 2, 3, 4]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchface.video.landmarks.detector import EYE_CORNERS, FaceDetection, FaceMesh, Roi

__all__ = ["detect_faces", "box_iou", "MultiFaceTracker", "SelectedFaceTracker",
           "largest_face_tracker", "TrackedFace", "face_tracks", "parse_faces"]


def parse_faces(value: str):
    """``--faces`` value: ``"largest"``, ``"all"`` or a face id ``N >= 0`` (int).

    Raises:
        ValueError: anything else.
    """
    v = str(value).strip().lower()
    if v in ("largest", "all"):
        return v
    if v.isdigit():
        return int(v)
    raise ValueError(f"--faces must be 'largest', 'all' or a face id N >= 0, got {value!r}")


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes ``a (A, 4)`` and ``b (B, 4)`` (``x0, y0, x1, y1``): ``(A, B)``."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_a[:, None] + area_b[None] - inter, 1e-12)


def detect_faces(detector, image: np.ndarray, *, tiles: bool = True,
                 iou_merge: float = 0.3) -> list:
    """Every face in a BGR image.

    Args:
        detector: a :class:`~torchface.video.landmarks.detector.BlazeFace`.
        image: ``(H, W, 3)`` uint8 BGR.
        tiles: also look at four overlapping quarters (60 % of each side) for small faces.
        iou_merge: boxes overlapping more than this are one face (the best score is kept).

    Returns:
        list of :class:`~torchface.video.landmarks.detector.FaceDetection`, best score first.
    """
    found = list(detector.detect(image))
    h, w = image.shape[:2]
    if tiles and min(h, w) >= 64:
        tw, th = int(round(0.6 * w)), int(round(0.6 * h))
        for x0 in (0, w - tw):
            for y0 in (0, h - th):
                crop = np.ascontiguousarray(image[y0:y0 + th, x0:x0 + tw])
                for d in detector.detect(crop):
                    off = np.array([x0, y0], np.float32)
                    found.append(FaceDetection(d.box + np.tile(off, 2), d.keypoints + off,
                                               d.score))
    found.sort(key=lambda d: -d.score)
    kept: list = []
    for d in found:
        if kept and box_iou(d.box, np.stack([k.box for k in kept])).max() > iou_merge:
            continue
        kept.append(d)
    return kept


def _box_of(landmarks: np.ndarray) -> np.ndarray:
    lo, hi = landmarks[:, :2].min(0), landmarks[:, :2].max(0)
    return np.concatenate([lo, hi]).astype(np.float32)


@dataclass
class TrackedFace:
    """One face in one frame: its id, the face mesh's result and its box (pixels)."""

    id: int
    face: FaceMesh
    box: np.ndarray

    @property
    def area(self) -> float:
        b = self.box
        return float((b[2] - b[0]) * (b[3] - b[1]))


class MultiFaceTracker:
    """Every face of a video, each with an id that stays with it (see the module docstring).

    Args:
        models_dir: model cache folder.
        detect_every: frames between two detector runs while faces are tracked (new faces
            appear at most this late).
        iou_match: box IoU above which a detection is a tracked face.
        min_detection_score, min_tracking_score: as for
            :class:`~torchface.video.landmarks.detector.FaceTracker`.
        static: every call is a new image (detect always; ids still follow by IoU).
        forget_after: frames a lost face's id waits for the face to come back at the same
            place (it then keeps its id; elsewhere it would be a new face).

    Raises:
        ModelNotInstalledError: the models are not installed.
    """

    def __init__(self, models_dir=None, *, detect_every: int = 10, iou_match: float = 0.3,
                 min_detection_score: float = 0.5, min_tracking_score: float = 0.5,
                 static: bool = False, forget_after: int = 90) -> None:
        from torchface.video.landmarks.detector import BlazeFace, FaceMeshModel

        self.forget_after = int(forget_after)
        self.detector = BlazeFace(models_dir, min_score=min_detection_score)
        self.mesh = FaceMeshModel(models_dir)
        self.min_tracking_score = float(min_tracking_score)
        self.detect_every = max(1, int(detect_every))
        self.iou_match = float(iou_match)
        self.static = bool(static)
        self.reset()

    def reset(self) -> None:
        """Forget all faces (ids start again at 0)."""
        self._faces: dict[int, np.ndarray] = {}
        self._lost: dict[int, tuple] = {}  # id -> (box, frames since it was lost)
        self._next_id = 0
        self._since_detect = 0

    def _mesh(self, image, roi, detected, box=None):
        landmarks, score = self.mesh.run(image, roi)
        if score < self.min_tracking_score:
            return None
        return FaceMesh(landmarks, score, roi, detected, box)

    def process(self, image: np.ndarray) -> list:
        """The faces in one frame.

        Args:
            image: ``(H, W, 3)`` uint8 BGR.

        Returns:
            list of :class:`TrackedFace`, sorted by id.
        """
        from torchface.video.landmarks.detector import _check_image

        image = _check_image(image)
        out: dict[int, TrackedFace] = {}
        if not self.static:
            for fid, lm in self._faces.items():
                roi = Roi.from_points(lm[:, :2], lm[EYE_CORNERS[0], :2], lm[EYE_CORNERS[1], :2])
                face = self._mesh(image, roi, False)
                if face is not None:
                    out[fid] = TrackedFace(fid, face, _box_of(face.landmarks))
        lost = len(out) < len(self._faces)
        self._since_detect += 1
        if self.static or not self._faces or lost or self._since_detect >= self.detect_every:
            self._since_detect = 0
            dets = detect_faces(self.detector, image)
            new = []
            for det in dets:
                if out and box_iou(det.box, np.stack([f.box for f in out.values()])).max() > \
                        self.iou_match:
                    continue
                kp = det.keypoints
                face = self._mesh(image, Roi.from_points(det.box.reshape(2, 2), kp[0], kp[1]),
                                  True, det.box)
                if face is not None:
                    new.append(TrackedFace(-1, face, _box_of(face.landmarks)))
            # a face lost and found again keeps its id when it is where it was
            old = {fid: _box_of(lm) for fid, lm in self._faces.items() if fid not in out}
            old.update({fid: box for fid, (box, _) in self._lost.items()
                        if fid not in out and fid not in old})
            for f in sorted(new, key=lambda f: float(f.box[0] + f.box[2])):
                fid = None
                if old:
                    ids = list(old)
                    iou = box_iou(f.box, np.stack([old[i] for i in ids]))[0]
                    if iou.max() > self.iou_match:
                        fid = ids[int(iou.argmax())]
                        del old[fid]
                if fid is None:
                    fid = self._next_id
                    self._next_id += 1
                f.id = fid
                out[fid] = f
        # faces that drifted onto one another: the older id stays
        for fid in sorted(out):
            if fid not in out:
                continue
            for other in [o for o in sorted(out) if o > fid]:
                if box_iou(out[fid].box, out[other].box)[0, 0] > 0.5:
                    del out[other]
        for fid, lm in self._faces.items():
            if fid not in out:
                self._lost[fid] = (_box_of(lm), 0)
        self._lost = {fid: (box, age + 1) for fid, (box, age) in self._lost.items()
                      if fid not in out and age < self.forget_after}
        self._faces = {fid: f.face.landmarks for fid, f in out.items()}
        return [out[k] for k in sorted(out)]

    __call__ = process


class SelectedFaceTracker:
    """One chosen face, with the ``process(image) -> FaceMesh | None`` interface of
    :class:`~torchface.video.landmarks.detector.FaceTracker` (what the sequence tracker takes).

    Args:
        which: ``"largest"``: the largest face (chosen when a face is detected, then
            followed); an int ``N``: the face with id ``N`` of :class:`MultiFaceTracker`.
        models_dir: model cache folder.

    Attributes:
        max_faces: the most faces seen in one frame so far.
    """

    def __init__(self, which="largest", models_dir=None) -> None:
        self.which = which
        self.multi = MultiFaceTracker(models_dir)
        self.max_faces = 0
        self._id = None if which == "largest" else int(which)

    def process(self, image: np.ndarray):
        faces = self.multi.process(image)
        self.max_faces = max(self.max_faces, len(faces))
        if not faces:
            self._id = None if self.which == "largest" else self._id
            return None
        if self._id is None or not any(f.id == self._id for f in faces):
            if self.which != "largest":
                return None
            self._id = max(faces, key=lambda f: f.area).id
        return next(f.face for f in faces if f.id == self._id)

    __call__ = process


def face_tracks(source, *, fps: float | None = None, models_dir=None, progress=None):
    """Every face of a video, image or folder, tracked with ids (one pass over the frames).

    Args:
        source: a video, an image, a folder of images (see
            :func:`torchface.video.open_frames`).
        fps: frame rate for image folders.
        models_dir: model cache folder.
        progress: as :class:`torchface.video.tracking.progress.Progress`.

    Returns:
        ``(tracks, boxes)``: ``tracks`` maps a face id to its
        :class:`~torchface.video.landmarks.files.LandmarkTrack` (``mediapipe468``, all ``T``
        frames, ``valid`` where the face was found, ``scores``); ``boxes`` is a list of rows
        ``(frame, face, x0, y0, x1, y1, score)``.
    """
    from torchface.video import open_frames
    from torchface.video.landmarks.files import LandmarkTrack
    from torchface.video.tracking.progress import Progress

    frames = open_frames(source, fps=fps) if fps else open_frames(source)
    multi = MultiFaceTracker(models_dir, static=frames.kind in ("image", "folder"))
    per_frame = []
    with Progress(len(frames), "finding faces", enabled=progress) as bar:
        for i, _, image in frames:
            per_frame.append((i, multi.process(image)))
            bar.update(1)
    T = len(per_frame)
    ids = sorted({f.id for _, faces in per_frame for f in faces})
    tracks, boxes = {}, []
    for fid in ids:
        lm = np.full((T, 468, 3), np.nan, np.float32)
        valid = np.zeros(T, bool)
        scores = np.zeros(T, np.float32)
        for j, (i, faces) in enumerate(per_frame):
            for f in faces:
                if f.id == fid:
                    lm[j] = f.face.landmarks
                    valid[j] = True
                    scores[j] = f.face.score
                    boxes.append((i, fid, *map(float, f.box), float(f.face.score)))
        tracks[fid] = LandmarkTrack(landmarks=np.nan_to_num(lm), scheme="mediapipe468",
                                    fps=frames.fps, image_size=frames.size, valid=valid,
                                    scores=scores)
    boxes.sort()
    return tracks, boxes


def _area(box) -> float:
    return float((box[2] - box[0]) * (box[3] - box[1]))


def largest_face_tracker(models_dir=None, **kwargs):
    """A :class:`~torchface.video.landmarks.detector.FaceTracker` that takes the *largest* detected
    face
    (not the best scored) and counts the faces it saw in ``max_faces`` (``--faces largest``).

    Args:
        models_dir, kwargs: as for ``FaceTracker``.
    """
    from torchface.video.landmarks.detector import FaceTracker

    class LargestFaceTracker(FaceTracker):
        max_faces = 0

        def _detect(self, image):
            dets = sorted(self.detector.detect(image), key=lambda d: -_area(d.box))
            self.max_faces = max(self.max_faces, len(dets))
            for det in dets:
                kp = det.keypoints
                roi = Roi.from_points(det.box.reshape(2, 2), kp[0], kp[1])
                face = self._from_roi(image, roi, True, det.box)
                if face is not None:
                    return face
            return super()._detect(image) if self._haar is not None else None

    return LargestFaceTracker(models_dir, **kwargs)
