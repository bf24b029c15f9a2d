"""ViViD's dataset facts: sequence names, train/test partition, test groups, the paper's numbers.

Everything here is data about the dataset and the paper, no logic beyond lookups; the split
*planning* (protocols, validation hold-outs) is :mod:`thermodepth.data.splits`, the evaluation is
:mod:`thermodepth.evaluation`, the results tables :mod:`thermodepth.report`.

The sequence names and the train/test partition are upstream's (ThermalMonoDepth's
``VIVID_raw_loader``; the paper, Sec. VI-A: 5 indoor + 2 outdoor training sequences, the rest
test). ``aggresive`` is ViViD's own spelling. The test groups are the columns of the paper's
Table I, the pose sequences those of its Table II.

This module imports nothing from the project, so that readers of the metrics files (the
``report`` stage) do not depend on the network, the geometry or torch.
"""

from __future__ import annotations

SCENES: tuple[str, ...] = ("indoor", "outdoor")
"""Scene types, trained and evaluated separately as in the paper."""

TRAIN: dict[str, tuple[str, ...]] = {
    "indoor": (
        "indoor_aggresive_global",
        "indoor_unstable_local",
        "indoor_robust_global",
        "indoor_robust_local",
        "indoor_unstable_global",
    ),
    "outdoor": ("outdoor_robust_day1", "outdoor_robust_day2"),
}
TEST: dict[str, tuple[str, ...]] = {
    "indoor": (
        "indoor_robust_dark",
        "indoor_robust_varying",
        "indoor_aggresive_dark",
        "indoor_unstable_dark",
        "indoor_aggresive_local",
    ),
    "outdoor": ("outdoor_robust_night1", "outdoor_robust_night2"),
}
# Upstream's validation lists (test sequences!), used by the ``paper`` protocol only.
PAPER_VAL: dict[str, tuple[str, ...]] = {
    "indoor": ("indoor_robust_dark", "indoor_aggresive_local"),
    "outdoor": ("outdoor_robust_night1",),
}
# Held-out training sequence of the ``default`` protocol when no ``<scene>_val*`` exists:
# ``indoor_robust_local`` (its motion profile stays represented in training by
# ``indoor_robust_global``) and ``outdoor_robust_day2`` (leaving ``day1`` to train on; outdoor has
# only two training sequences).
DEFAULT_HOLDOUT: dict[str, str] = {
    "indoor": "indoor_robust_local",
    "outdoor": "outdoor_robust_day2",
}

# The varying-illumination sequence and its well-lit subset (written when a frame list is given).
VARYING_SEQ = "indoor_robust_varying"
WELL_LIT_SEQ = "indoor_robust_varying_lit"
# The name upstream's preparation script gives the same subset (official processed ViViD).
UPSTREAM_WELL_LIT_SEQ = "indoor_robust_varying_well_lit"

# Table I groups: group name → (scene, test sequences). Indoor lit = the test sequences without
# "dark" (the well-lit subset replaces the full varying sequence when it exists).
TEST_GROUPS: dict[str, tuple[str, tuple[str, ...]]] = {
    "indoor_lit": ("indoor", ("indoor_aggresive_local", VARYING_SEQ)),
    "indoor_dark": (
        "indoor",
        ("indoor_robust_dark", "indoor_unstable_dark", "indoor_aggresive_dark"),
    ),
    "outdoor_night": ("outdoor", ("outdoor_robust_night1", "outdoor_robust_night2")),
}
GROUP_LABELS: dict[str, str] = {
    "indoor_lit": "Indoor Well-lit",
    "indoor_dark": "Indoor Dark",
    "outdoor_night": "Outdoor Night",
}
"""Table I's column headings of the groups."""

# Table II's sequences (paper: M_slow+I_dark, M_slow+I_vary, M_aggressive+I_local; night 1, 2).
POSE_SEQUENCES: dict[str, tuple[str, ...]] = {
    "indoor": ("indoor_robust_dark", "indoor_robust_varying", "indoor_aggresive_local"),
    "outdoor": ("outdoor_robust_night1", "outdoor_robust_night2"),
}
POSE_LABELS: dict[str, str] = {
    "indoor_robust_dark": "M_slow + I_dark",
    "indoor_robust_varying": "M_slow + I_vary",
    "indoor_aggresive_local": "M_aggressive + I_local",
    "outdoor_robust_night1": "M_slow + I_night (1)",
    "outdoor_robust_night2": "M_slow + I_night (2)",
}

# The paper's own results ("Ours" rows of Tables I and II; real ViViD, 200 epochs), printed
# beside ours for reference. Not comparable on the synthetic source; same protocol otherwise.
PAPER_DEPTH: dict[str, tuple[float, ...]] = {  # abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3
    "indoor_lit": (0.152, 0.121, 0.538, 0.196, 0.814, 0.965, 0.992),
    "indoor_dark": (0.149, 0.109, 0.517, 0.192, 0.813, 0.969, 0.994),
    "outdoor_night": (0.109, 0.703, 4.132, 0.150, 0.887, 0.980, 0.994),
}
PAPER_POSE: dict[str, tuple[float, float, float, float]] = {  # ATE mean, std, RE mean, std
    "indoor_robust_dark": (0.0059, 0.0032, 0.0082, 0.0058),
    "indoor_robust_varying": (0.0054, 0.0042, 0.0083, 0.0102),
    "indoor_aggresive_local": (0.0293, 0.0180, 0.0489, 0.0328),
    "outdoor_robust_night1": (0.0546, 0.0282, 0.0287, 0.0142),
    "outdoor_robust_night2": (0.0509, 0.0266, 0.0271, 0.0123),
}


def depth_groups(scene: str) -> list[str]:
    """Table I groups of a scene type, in the paper's order.

    >>> depth_groups("indoor")
    ['indoor_lit', 'indoor_dark']
    """
    return [g for g, (s, _) in TEST_GROUPS.items() if s == scene]
