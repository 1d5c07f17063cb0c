"""The SMPL-format body: model files, rotations, forward kinematics and skinning (numpy only)."""
from runtime.body.lbs import (PosedBody, body_height, forward_kinematics, pose_body, pose_joints, shape_body,
                              skin_points)
from runtime.body.model import (DEFAULT_BODY_PATH, BodyModel, BodyModelError, body_model_from_arrays,
                                load_body_model, save_body_model)

__all__ = ["BodyModel", "BodyModelError", "DEFAULT_BODY_PATH", "PosedBody", "body_height",
           "body_model_from_arrays", "forward_kinematics", "load_body_model", "pose_body", "pose_joints",
           "save_body_model", "shape_body", "skin_points"]
