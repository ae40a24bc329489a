"""GraspNet-1Billion AP evaluation (graspnetAPI's procedure, vectorised).

* :func:`evaluate_frame` — one frame: (N, 17) camera-frame grasps + :class:`SceneGeometry` → :class:`FrameResult`.
* :func:`evaluate_dump` — a graspnetAPI dump folder against a GraspNet-format root → :class:`EvalReport`.
* :class:`SceneLoader` — reads the frame geometry (models, poses, table) from a root.
"""

from modfl.grasp.eval.dump import EvalReport, SceneResult, ap_summary, evaluate_dump, evaluate_scene
from modfl.grasp.eval.frame import FrameResult, evaluate_frame, precision_at_k
from modfl.grasp.eval.scene import ObjectModel, SceneGeometry, SceneLoader, load_object_model

__all__ = [
    "EvalReport",
    "FrameResult",
    "ObjectModel",
    "SceneGeometry",
    "SceneLoader",
    "SceneResult",
    "ap_summary",
    "evaluate_dump",
    "evaluate_frame",
    "evaluate_scene",
    "load_object_model",
    "precision_at_k",
]
