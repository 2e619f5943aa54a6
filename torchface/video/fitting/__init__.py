"""Fitting: what enters is one batch of landmark frames of a scheme and a rig with its
correspondence; what leaves is, per frame, a head pose ``(6,)`` and weights ``(N,)`` with the
fit's residual.

:mod:`.solver` (``SequenceSolver``: the joint Gauss-Newton fit of pose and eq (9)) on the camera
and lifting of :mod:`.lift`, the person's neutral (:mod:`.neutral`), the landmark network's
own motion of each shape (:mod:`.detector_basis`), the read-out of what landmarks cannot see
(:mod:`.readout`), the head rotation fused with the network's (:mod:`.orientation`), the
smoothers (:mod:`.smoothing`) and the one-frame fit in NumPy (:mod:`.frame_fit`). Nothing here
reads a file or a video.
"""
