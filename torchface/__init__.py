"""torchface: FACS blendshape expression reproduction in PyTorch.

Implements Yu & Liu, "Regression-Based Facial Expression Optimization" (IEEE THMS 2014):
a sketched expression -> Action-Unit blendshape weights (eq 9) -> the full face (eq 1 / eq 12),
and takes it to frame-by-frame reproduction from video.

Public names are imported lazily (``import torchface`` stays fast and does not pull in
OpenCV or matplotlib until a function that needs them is used).
"""

from __future__ import annotations

from torchface.lazy import lazy_exports

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS = {
    # core (eq 1-10)
    "BlendshapeRig": "torchface.core.rig",
    "blendshape": "torchface.core.rig",
    "load_rig": "torchface.io.rigs",
    "save_rig": "torchface.io.rigs",
    "read_obj": "torchface.io.obj",
    "write_obj": "torchface.io.obj",
    "ExpressionRegression": "torchface.core.regression",
    "regression_objective": "torchface.core.regression",
    "rms_error": "torchface.core.regression",
    "RegressionSystem": "torchface.core.fit",
    "solve_box_qp": "torchface.core.solvers",
    "fit_weights": "torchface.core.fit",
    "sweep_gamma": "torchface.core.fit",
    "SweepResult": "torchface.core.fit",
    "default_lambda": "torchface.core.fit",
    # Laplacian (eq 11-15) and Algorithm 1
    "laplacian_matrix": "torchface.core.laplacian",
    "LaplacianDeformer": "torchface.core.laplacian",
    "optimize_expression": "torchface.core.algorithm",
    "ExpressionResult": "torchface.core.algorithm",
    "plot_gamma_curve": "torchface.export.gamma_plot",
    # intermediate model space
    "register": "torchface.retarget.registration",
    "barycentric_map": "torchface.retarget.barycentric",
    "transfer_blendshapes": "torchface.retarget.transfer",
    "optimize_sketch": "torchface.retarget.intermediate",
    "IntermediateSpace": "torchface.retarget.intermediate",
    "SketchResult": "torchface.retarget.intermediate",
    "RegistrationResult": "torchface.retarget.registration",
    "BarycentricMap": "torchface.retarget.barycentric",
    # video
    "track": "torchface.video.tracking.tracker",
    "track_iter": "torchface.video.tracking.tracker",
    "TrackResult": "torchface.video.tracking.tracker",
    "TrackOptions": "torchface.video.tracking.options",
    "Calibration": "torchface.video.tracking.calibration",
    "synthesize_landmarks": "torchface.synthetic",
    "open_frames": "torchface.video.landmarks.sources",
    "FaceTracker": "torchface.video.landmarks.detector",
    "detect_landmarks": "torchface.video.landmarks.detect",
    "LandmarkTrack": "torchface.video.landmarks.files",
    "read_landmarks": "torchface.video.landmarks.files",
    "write_landmarks": "torchface.video.landmarks.files",
    "scheme_vertices": "torchface.video.landmarks.schemes",
    # built-in rig and pictures
    "load_builtin_rig": "torchface.builtin",
    "render_mesh": "torchface.render.raster",
}

__all__, __getattr__, __dir__ = lazy_exports("torchface", _EXPORTS, extra=("__version__",))
