"""torchface: FACS blendshape expression reproduction in PyTorch.

Implements Yu & Liu, "Regression-Based Facial Expression Optimization" (IEEE THMS 2014):
a sketched expression -> Action-Unit blendshape weights (eq 9) -> the full face (eq 1 / eq 12),
and takes it to frame-by-frame reproduction from video.

Public names are imported lazily (``import torchface`` stays fast and does not pull in
OpenCV or matplotlib until a function that needs them is used).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS = {
    # core (eq 1-10)
    "BlendshapeRig": "torchface.rig",
    "blendshape": "torchface.rig",
    "load_rig": "torchface.io.rigs",
    "save_rig": "torchface.io.rigs",
    "read_obj": "torchface.io.obj",
    "write_obj": "torchface.io.obj",
    "ExpressionRegression": "torchface.regression",
    "regression_objective": "torchface.regression",
    "rms_error": "torchface.regression",
    "RegressionSystem": "torchface.regression",
    "solve_box_qp": "torchface.solvers",
    "fit_weights": "torchface.optimize",
    "sweep_gamma": "torchface.optimize",
    "SweepResult": "torchface.optimize",
    "DEFAULT_LAMBDA": "torchface.optimize",
    "default_lambda": "torchface.optimize",
    # Laplacian (eq 11-15) and Algorithm 1
    "laplacian_matrix": "torchface.laplacian",
    "LaplacianDeformer": "torchface.laplacian",
    "optimize_expression": "torchface.algorithm",
    "ExpressionResult": "torchface.algorithm",
    "plot_gamma_curve": "torchface.export.gamma_plot",
    # intermediate model space
    "register": "torchface.registration",
    "barycentric_map": "torchface.registration",
    "transfer_blendshapes": "torchface.transfer",
    "optimize_sketch": "torchface.intermediate",
    "IntermediateSpace": "torchface.intermediate",
    "SketchResult": "torchface.intermediate",
    "RegistrationResult": "torchface.registration",
    "BarycentricMap": "torchface.registration",
    # video
    "track": "torchface.sequence",
    "track_iter": "torchface.sequence",
    "TrackResult": "torchface.sequence",
    "synthesize_landmarks": "torchface.sequence",
    "open_frames": "torchface.landmarks.sources",
    "FaceTracker": "torchface.landmarks.detector",
    "detect_landmarks": "torchface.landmarks.track",
    "LandmarkTrack": "torchface.landmarks.files",
    "read_landmarks": "torchface.landmarks.files",
    "write_landmarks": "torchface.landmarks.files",
    "scheme_vertices": "torchface.landmarks.schemes",
    # built-in rig and pictures
    "load_builtin_rig": "torchface.builtin",
    "render_mesh": "torchface.render",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'torchface' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
