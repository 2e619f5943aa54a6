"""Several faces: all five of py-feat's group photo with ids, ids that stay with their faces
across frames, a chosen face, and ``track --faces all`` outputs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from torchface.video.tracking.faces import box_iou, face_tracks, parse_faces


def test_parse_faces_and_iou():
    assert parse_faces("all") == "all" and parse_faces("Largest") == "largest"
    assert parse_faces("3") == 3
    for bad in ("-1", "two", ""):
        with pytest.raises(ValueError, match="--faces"):
            parse_faces(bad)
    iou = box_iou([[0, 0, 2, 2]], [[1, 1, 3, 3], [0, 0, 2, 2], [5, 5, 6, 6]])
    np.testing.assert_allclose(iou, [[1 / 7, 1.0, 0.0]])


def test_group_photo_gives_five_faces(feat_media, models_dir):
    tracks, boxes = face_tracks(feat_media / "multi_face.jpg", models_dir=models_dir,
                                progress=False)
    assert sorted(tracks) == [0, 1, 2, 3, 4]
    assert all(t.valid.all() and t.landmarks.shape == (1, 468, 3) for t in tracks.values())
    b = np.array([row[2:6] for row in boxes])
    # five different faces, ids left to right
    iou = box_iou(b, b)
    assert (iou[~np.eye(5, dtype=bool)] < 0.1).all()
    centres = (b[:, 0] + b[:, 2]) / 2
    assert (np.diff(centres[np.argsort([row[1] for row in boxes])]) > 0).all()


def test_ids_follow_their_faces(feat_media, models_dir):
    """A real clip beside its mirror image: two faces, each id on its own side in every
    frame, also when the left face is hidden for a while and comes back."""
    cap = cv2.VideoCapture(str(feat_media / "single_face.mp4"))
    frames = []
    while len(frames) < 24:
        ok, f = cap.read()
        if not ok:
            break
        f = cv2.resize(f, (320, 180))
        left = f.copy()
        if 8 <= len(frames) < 12:
            left[:] = 40  # the left face leaves
        frames.append(np.concatenate([left, f[:, ::-1]], 1))
    tracks, boxes = face_tracks(np.stack(frames), models_dir=models_dir, progress=False)
    assert sorted(tracks) == [0, 1]
    for frame, fid, x0, _, x1, _, _ in boxes:
        side = 0 if (x0 + x1) / 2 < 320 else 1
        assert side == fid, (frame, fid)
    assert tracks[1].valid.all()
    # back within one detector interval (10 frames), with its old id
    assert not tracks[0].valid[8:12].any() and tracks[0].valid[:8].all() and \
        tracks[0].valid[22:].all()


@pytest.mark.slow  # five single-face runs (about 8 s of CPU)
def test_track_all_faces_cli(tmp_path, capsys, feat_media, models_dir):
    from torchface.cli import main
    from torchface.export.csv import read_weights_csv

    out = tmp_path / "o"
    code = main(["track", str(feat_media / "multi_face.jpg"), "--faces", "all", "--out",
                 str(out), "--no-preview"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert "tracked 5 faces (ids 0, 1, 2, 3, 4)" in cap.out
    rows = (out / "faces.csv").read_text().splitlines()
    assert rows[0] == "frame,face,x0,y0,x1,y1,score" and len(rows) == 6
    assert sorted(int(r.split(",")[1]) for r in rows[1:]) == [0, 1, 2, 3, 4]
    for k in range(5):
        data = read_weights_csv(out / f"face_{k}" / "weights.csv")
        assert data["face_found"].all() and len(data["frame"]) == 1
    # one chosen face; the default says that others were left out
    assert main(["track", str(feat_media / "multi_face.jpg"), "--out", str(tmp_path / "l"),
                 "--no-preview"]) == 0
    assert "faces in a frame; tracked the largest" in capsys.readouterr().err
    # per-frame confidence: the face mesh's score and the reprojection error
    head, row = (tmp_path / "l" / "confidence.csv").read_text().splitlines()
    assert head == "frame,face_found,score,residual_px,residual_iod,rms"
    frame, found, score, res, res_iod, rms = row.split(",")
    assert (frame, found) == ("0", "1") and 0.5 < float(score) <= 1
    # one photo is its own neutral: the fit is exact there (a fraction of a pixel, about 0)
    assert 0 <= float(res_iod) < 0.01 and 0 <= float(res) < 0.5 and 0 <= float(rms) < 1e-3
    assert main(["track", str(feat_media / "multi_face.jpg"), "--faces", "x", "--out",
                 str(tmp_path / "x")]) == 2
    assert "--faces must be" in capsys.readouterr().err
