"""The vocabulary of the evaluation metrics files: method names and metric names.

``metrics/depth_<scene>.json`` and ``metrics/pose_<scene>.json`` are written by
:mod:`thermodepth.evaluation` and read by :mod:`thermodepth.report` and
:mod:`thermodepth.summary`; training validation (:mod:`thermodepth.training.validation`) scores
the same baselines. The keys live here, in a module that imports nothing, so that the readers do
not depend on the network, the geometry or torch.
"""

from __future__ import annotations

DEPTH_METRIC_KEYS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
"""Eigen metrics in the paper's Table I column order (errors, then accuracies)."""

OURS = "ours"
"""The evaluated network's results (``groups.<group>.ours``)."""
CONSTANT = "constant_depth"
"""Depth baseline: one depth everywhere (after median scaling: the image's median GT depth)."""
LAYOUT = "layout_prior"
"""Depth baseline: the per-row median of the training split's GT depth."""
DEPTH_BASELINES: tuple[str, ...] = (LAYOUT, CONSTANT)
"""Image-free depth baselines of each group (``groups.<group>.<name>``), in report order."""

STATIC = "static"
"""Pose baseline: the identity relative pose (a camera that never moves)."""
CONSTANT_VELOCITY = "constant_velocity"
"""Pose baseline: every step the training split's mean consecutive-frame motion."""
POSE_BASELINES: tuple[str, ...] = (STATIC, CONSTANT_VELOCITY)
"""The image-free pose baselines, scored by training validation and ``eval_pose`` alike."""
ALIGNMENT_CV = "alignment_cv"
"""Pose baseline of ``eval_pose`` only: the rotation estimated by image alignment
(:func:`thermodepth.rotation_alignment.estimate_rotation`, on the frames as the model sees them)
with the constant-velocity step's translation; what ``model.pose_prior:
rotation_from_alignment`` gives with a pose network that learned only the mean translation."""
ORB_ESSENTIAL = "orb_essential"
"""Pose baseline of ``eval_pose`` only: OpenCV ORB matches on the mapped frames, a RANSAC
essential matrix and ``recoverPose`` per consecutive pair (:mod:`thermodepth.evaluation.two_view`),
the classical stand-in for Table II's ORB-SLAM2 row; its entry also holds ``failed_fraction``."""
EVAL_POSE_BASELINES: tuple[str, ...] = (*POSE_BASELINES, ALIGNMENT_CV, ORB_ESSENTIAL)
"""The pose baselines of ``metrics/pose_<scene>.json`` (``sequences.<seq>.baselines.<name>``),
in report order."""
