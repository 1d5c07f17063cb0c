"""The model's configuration: the four networks' sizes and encodings, and the ablation switches.

Frozen dataclasses with a docstring per field; ``training.config`` turns them into command-line
flags and reads them from JSON, so defaults live here, a file overrides them, and the command
line overrides the file.
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class MLPConfig:
    """One multilayer perceptron."""

    width: int = 128
    """Units per hidden layer."""
    depth: int = 4
    """Hidden layers."""
    skips: tuple[int, ...] = ()
    """Hidden layers (0-based) whose input gets the network input concatenated again (DeepSDF skips)."""
    activation: str = "leaky_relu"
    """leaky_relu, relu or softplus (softplus is 3-6x slower in onnxruntime here: avoid it in what is exported)."""
    negative_slope: float = 0.1
    """Slope of leaky_relu below zero (the official code's 0.1)."""


@dataclass(frozen=True)
class ModelConfig:
    """Neural-GIF: f_w (canonical mapping), f_def (displacement), f_CSDF (canonical SDF), f_norm."""

    skinning: str = "learned"
    """How posed points find their blend weights: ``learned`` (f_w, Sec. 3.1), ``nearest_body``
    (copied from the nearest posed body vertex: the first ablation of the paper's Table 2) or
    ``residual`` (f_w's logits added to the log of the nearest body vertex's weights: f_w starts
    from them and learns where the clothing leaves them)."""
    prior_floor: float = 1e-3
    """``residual``: the prior's weights are floored at this before their log, so f_w can give a
    joint the nearest body vertex has no weight for some (a logit of log(1 / prior_floor) for even odds)."""
    contact_radius: float = 0.0
    """Metres; ``residual`` and ``nearest_body`` only. A point whose nearest posed body vertex is on an
    arm (a shoulder, elbow, wrist or hand joint's) and that lies this close to a vertex off the arms
    (a hand on the skirt, an arm against the side) is un-posed by both vertices' weights and keeps
    the smaller signed distance: the union of the two parts, as SNARF keeps the best of its
    correspondences. Training and the runtime do the same; 0: one skinning."""
    contact_margin: float = 0.0
    """Metres, with ``contact_radius``: a point whose nearest vertex is on an arm is in contact too
    when its nearest vertex off the arms is at most this much farther than that one, however deep.
    With the radius alone a point inside the chest, nearest to the arm beside it and just beyond
    the radius from every torso vertex, is skinned with the arm only and reads outside: a seam in
    the field inside the subject (``runtime.skin.contact_alternatives``); 0: the radius alone (the
    ``residual-contact`` preset sets 5 cm)."""
    displacement: bool = True
    """Use f_def (Sec. 3.2); off is the second ablation of Table 2."""
    weights_net: MLPConfig = field(default_factory=lambda: MLPConfig(width=128, depth=3))
    """f_w: posed point (in the pelvis frame) and joint distances -> 24 blend weights (softmax)."""
    weights_freqs: int = 4
    """Positional-encoding frequencies of the point for f_w (0: the raw point only)."""
    deform_net: MLPConfig = field(default_factory=lambda: MLPConfig(width=128, depth=3))
    """f_def: canonical point, weighted pose, canonical joint distances -> 3D offset."""
    deform_freqs: int = 6
    """Positional-encoding frequencies of the canonical point for f_def."""
    deform_scale: float = 0.05
    """f_def's output is multiplied by this (metres), so it starts small and stays well scaled."""
    sdf_net: MLPConfig = field(default_factory=lambda: MLPConfig(width=128, depth=4, skips=(2,)))
    """f_CSDF: canonical point + offset, weighted pose, joint distances -> signed distance."""
    sdf_freqs: int = 8
    """Positional-encoding frequencies of the canonical point for f_CSDF: the finest detail it can hold is
    about coordinate_scale / 2**sdf_freqs."""
    normal_net: MLPConfig = field(default_factory=lambda: MLPConfig(width=64, depth=3))
    """f_norm: the same inputs as f_CSDF -> a canonical normal, turned to posed space (Eq. 5)."""
    normal_freqs: int = 6
    """Positional-encoding frequencies of the canonical point for f_norm."""
    coordinate_scale: float = 1.0
    """Points are divided by this (metres) before positional encoding: about the body's half-extent."""
    pose_root: bool = False
    """Feed the global orientation in the weighted pose w o theta. Off by default: the garments
    here do not depend on heading, and keeping it forces the networks to learn that invariance."""
    bone_coordinates: bool = True
    """Also give f_w the point in each bone's rest frame (B_i^-1 p, 72 values): for a point that moves
    with bone i that is the same in every pose, which makes the weights easier to learn."""
    distances: str = "metres"
    """The pose encoding P_theta, distances to the 24 joints: ``metres`` as they are, or ``l1``
    (divided by their sum, as the official code does; that leaves features of about 0.04 that vary by
    a few thousandths, which the networks here learn from much more slowly)."""
    canonical_distances: bool = False
    """f_def/f_CSDF/f_norm get the joint distances of the canonical point to the rest joints (the
    paper's P-bar); off (the default, as the official code): the posed-space distances f_w gets. The
    posed ones carry the pose to points whose blend weights do not: a skirt point weighted to the
    pelvis learns nothing of the legs from w o theta, but its distances to the knees tell it."""
    full_pose: bool = True
    """Also give f_def, f_CSDF and f_norm the whole pose theta (72 values, the root as ``pose_root``
    says) beside w o theta (the paper gives w o theta alone: False). A skirt's shape depends on both
    legs, and a skirt point weighted to one thigh sees only that hip's angles in w o theta. On the
    default subject's held-out poses it took Point2Surface from 2.71 to 1.88 mm and IoU from 0.941
    to 0.961 (docs/model.md, "The whole pose, not only the weighted pose"). The same for every
    point of a frame, so the runtime folds it into the first layers' biases: it costs nothing a
    point. With few training poses (a handful of real scans) it may learn correlations that do not
    hold; compare on held-out poses."""
    theta_encoding: str = "axis_angle"
    """How ``full_pose`` gives the whole pose: ``axis_angle``, its 72 values as the pose holds them, or
    ``rotation_matrix``, each joint's R - I (216 values, the features SMPL's own pose blend shapes are
    linear in). The garments' folds follow quantities such as a hip's flexion, arctan2(-R21, R11),
    which are smooth in R but not in the axis-angle vector once a joint turns about several axes.
    The same for every point of a frame either way, so the runtime folds it into the first layers'
    biases and training computes its share once per frame (a step costs the same). On the default
    subject's held-out poses it was level with ``axis_angle`` (1.74 against 1.76 mm, IoU 0.9651
    against 0.9645) and its normals 1 degree worse (docs/model.md, "Rotation matrices for the whole
    pose"), so it is off."""
    pose_modulation: bool = False
    """FiLM conditioning: a small network of the frame's pose (theta, the root as ``pose_root`` says,
    and the betas) gives every hidden layer of f_def, f_CSDF and f_norm a gain and a shift, so the
    pose can switch features on and off instead of only adding to the first layer's input. The
    same for every point of a frame: the runtime folds the shifts into the layers' biases and the
    gains into the next layers' weights once per call, so it adds no multiply-add a point (but the
    modulated layers take per-frame weights, which onnxruntime cannot pre-pack and ``precision=int8``
    leaves float32). Measured once on the default subject (docs/model.md, "Pose modulation"): worse on every
    figure, with an f_w that ran away in stage ii, so it is off until a stabilised run says otherwise."""
    modulation_net: MLPConfig = field(default_factory=lambda: MLPConfig(width=128, depth=1))
    """The modulation network (``pose_modulation``): pose -> 2 x depth x width values per network."""
    num_betas: int = 0
    """Shape coefficients fed to every network (0: a single-subject model). Above 0 the model is the
    multi-subject one of Sec. 3.4: betas join every sub-network's input and f_def-beta adds a
    shape-dependent offset before f_CSDF and f_norm."""
    shape_net: MLPConfig = field(default_factory=lambda: MLPConfig(width=64, depth=3))
    """f_def-beta (with ``num_betas`` > 0): canonical point and betas -> 3D offset (Eq. 6)."""
    shape_freqs: int = 4
    """Positional-encoding frequencies of the canonical point for f_def-beta."""
    shape_scale: float = 0.05
    """f_def-beta's output is multiplied by this (metres)."""


SAVED_BEFORE: dict[str, object] = {"full_pose": False, "theta_encoding": "axis_angle", "contact_margin": 0.0}
"""Model fields added after runs were first saved, with the value that reproduces those runs: a
saved configuration without the field means this value, not today's default."""


def saved_model_dict(model: dict) -> dict:
    """A saved run's ``model`` configuration (dict) with the fields it predates filled as it was trained."""
    return {**SAVED_BEFORE, **model}
