"""The only typed-in numbers of the report: the paper's real-robot results (its Sec. 5; a Franka
Research 3, 10 rollouts per condition and method), shown next to the measured ones, and the caveats
that say how this simulation differs from that study. Percentage points, or rates in %."""

from __future__ import annotations

from typing import Any

PAPER: dict[str, Any] = {
    # ABA − Vanilla task success, averaged per condition group (points)
    "aba_over_vanilla": {
        ("sweep-trash", "ID"): 15.0, ("object-in-cup", "ID"): 25.0,
        ("sweep-trash", "OOD background"): 20.0, ("object-in-cup", "OOD background"): 90.0,
        ("sweep-trash", "OOD object"): 76.0, ("object-in-cup", "OOD object"): 76.0,
    },
    "approx": {("sweep-trash", "OOD object"), ("object-in-cup", "OOD object")},  # "≈ +76 on both tasks"
    # baselines' task success on OOD objects (%)
    "baseline_ood_object": {
        ("sweep-trash", "dino-embed"): 36.7, ("sweep-trash", "policy-embed"): 33.3,
        ("object-in-cup", "dino-embed"): 0.0, ("object-in-cup", "policy-embed"): 0.0,
    },
    # ABA's feedback requests per rollout, mean ± standard error
    "feedback": {
        ("sweep-trash", "paper"): (3.8, 1.66), ("sweep-trash", "paper-bg"): (4.5, 1.2),
        ("sweep-trash", "doritos"): (5.2, 1.16),
        ("object-in-cup", "pen"): (2.1, 0.7), ("object-in-cup", "marker"): (1.3, 1.0),
        ("object-in-cup", "pen-bg"): (4.3, 1.73), ("object-in-cup", "battery"): (3.4, 1.62),
    },
    "feedback_pct_steps": {("sweep-trash", "doritos"): 6.0},  # "≈ 6 % of the rollout" (80 steps)
    # the paper's Sec. 5.1: Vanilla "was robust to the novel background" on sweep-trash, "completely
    # degraded" on object-in-cup
    "vanilla_robust_to_background": {"sweep-trash": True, "object-in-cup": False},
}
#: the column heading of each shadow baseline's paper number (the paper's DINOEmbed is DINOv2)
PAPER_BASELINE_COLUMNS = {"policy-embed": "PolicyEmbed (paper)", "dino-embed": "DINOEmbed (paper, DINOv2)"}
CAVEATS = (
    "These are simulation results, not a reproduction of the paper's real-robot study. The robot is a "
    "simulated Franka Panda in MuJoCo (contact physics, no welds) rather than a Franka Research 3 with a UMI "
    "gripper; the demonstrations are scripted, not teleoperated, so the ID data are cleaner and less "
    "multi-modal than human demonstrations; the expert is an oracle that answers every feedback request "
    "from a fixed correspondence table (services/expert/correspondences.toml), instead of a human typing "
    "descriptions; DINOEmbed uses an "
    "ImageNet EfficientNet-Lite0 backbone as a stand-in for DINOv2 (no DINOv2 weights can be downloaded "
    "here), so its numbers say nothing about DINOv2's dense-correspondence ability; and segmentation comes "
    "either from the simulator (ABA: exact masks and labels, the role Grounded Segment Anything plays in the "
    "paper) or from RGB alone with OpenCV (ABA-cv), neither of which is the paper's open-vocabulary "
    "segmenter. The objects are composites of a few primitive shapes with flat colours, so an OOD object can "
    "be visually much closer to (or further from) its functional twin than a real object is."
)
