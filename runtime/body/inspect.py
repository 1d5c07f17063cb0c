"""A summary of a body model that people (and ``--json``) can read."""
from __future__ import annotations

import numpy as np

from runtime.body.lbs import body_height, shape_body
from runtime.body.model import BodyModel


def describe_body(model: BodyModel) -> dict:
    """Counts, joint names, bone lengths (m), height (m), which blend shapes it has."""
    v, J = shape_body(model, None)
    J = J[0]
    bones = {model.joint_names[i]: round(float(np.linalg.norm(J[i] - J[p])), 4)
             for i, p in enumerate(model.parents) if p >= 0}
    meta = {k: v for k, v in model.meta.items() if isinstance(v, (str, int, float, bool))}
    return {
        "source": model.source,
        "vertices": model.num_vertices,
        "faces": int(len(model.faces)),
        "joints": len(model.joint_names),
        "joint_names": list(model.joint_names),
        "parents": [int(p) for p in model.parents],
        "bone_lengths_m": bones,
        "height_m": round(float(body_height(v[0])), 4),
        "has_shapedirs": bool(model.num_betas > 0 and np.any(model.shapedirs)),
        "num_betas": model.num_betas,
        "has_posedirs": model.has_posedirs,
        "meta": meta,
    }
