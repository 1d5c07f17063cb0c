"""The signed distance field of a clothed synthetic subject in a given pose.

Layers (tops, trousers, folds, soft tissue) are a thickness field over the body surface: a
point's distance is its signed distance to the posed body minus the thickness at its closest
body point, the thickness being interpolated from per-vertex values that depend on the pose.
A skirt is a solid of its own whose cross-section at each height is the hull of both legs, so
its surface between the legs moves when either leg does (what nearest-body skinning cannot
explain). The union of the two is the subject; marching cubes on it gives a scan.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.body import BodyModel, pose_body
from runtime.body.lbs import shape_body
from runtime.body.rotations import axis_angle_to_matrix
from runtime.mesh import barycentric, vertex_normals
from runtime.skeleton import JOINT_INDEX as JI
from training.data.synth.subjects import Subject


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


@dataclass(frozen=True)
class PoseFeatures:
    """The few pose quantities the garments respond to."""

    elbow_flex: np.ndarray
    """(2,) left, right elbow flexion, radians."""
    knee_flex: np.ndarray
    """(2,) left, right."""
    arm_lift: np.ndarray
    """(2,) upper-arm elevation: 0 hanging, 1 horizontal, 1.5 at most."""
    spine_flex: float
    """Forward bend of the three spine joints together, radians."""
    hip_flex: np.ndarray
    """(2,) hip flexion (leg forward), radians."""
    pelvis_accel: float = 0.0
    """Vertical acceleration of the pelvis, m/s^2 (from the last poses; dynamic subjects)."""


def pose_features(pose: np.ndarray, joints: np.ndarray, history: list[np.ndarray] | None = None,
                  fps: float = 30.0) -> PoseFeatures:
    """``pose`` (72,); ``joints`` (24, 3) posed joints; ``history``: posed pelvis positions of the
    previous frames (oldest first), used for the acceleration."""
    R = axis_angle_to_matrix(np.asarray(pose).reshape(24, 3))
    angle = lambda j: float(np.arccos(np.clip((np.trace(R[j]) - 1) / 2, -1, 1)))  # noqa: E731
    sides = ("left", "right")
    elbow = np.array([angle(JI[f"{s}_elbow"]) for s in sides])
    knee = np.array([angle(JI[f"{s}_knee"]) for s in sides])
    Rp = R[0]
    lift = []
    for s in sides:
        d = Rp.T @ (joints[JI[f"{s}_elbow"]] - joints[JI[f"{s}_shoulder"]])
        d /= max(np.linalg.norm(d), 1e-9)
        lift.append(np.clip(np.arccos(np.clip(-d[1], -1, 1)) / (np.pi / 2), 0.0, 1.5))
    # Forward bend: rotation taking +Y toward +Z about the joint's X axis.
    spine = sum(float(np.arctan2(R[j][2, 1], R[j][1, 1])) for j in (JI["spine1"], JI["spine2"], JI["spine3"]))
    # Leg forward (toward +Z) is a negative rotation about X.
    hip = np.array([float(np.arctan2(-R[JI[f"{s}_hip"]][2, 1], R[JI[f"{s}_hip"]][1, 1])) for s in sides])
    accel = 0.0
    if history is not None and len(history) >= 2:
        y0, y1, y2 = history[-2][1], history[-1][1], joints[0][1]
        accel = float((y2 - 2 * y1 + y0) * fps * fps)
    return PoseFeatures(elbow, knee, np.array(lift), spine, hip, accel)


class ClothedSubject:
    """A subject on a body: canonical (rest-pose) garment fields computed once, posed on demand."""

    def __init__(self, subject: Subject, body: BodyModel) -> None:
        self.subject = subject
        self.body = body
        self.betas = np.zeros(body.num_betas)
        b = np.asarray(subject.betas, dtype=float)[: body.num_betas]
        self.betas[: len(b)] = b
        v, J = shape_body(body, self.betas)
        self.rest_vertices, self.rest_joints = v[0], J[0]
        self._canonical()

    # -- canonical fields, in the rest T-pose (arms along +-X, facing +Z) ------------------------
    def _canonical(self) -> None:
        s, v, J, W = self.subject, self.rest_vertices, self.rest_joints, self.body.weights
        n = vertex_normals(v, self.body.faces)
        self.rest_normals = n
        x, y, z = v[:, 0], v[:, 1], v[:, 2]
        ax = np.abs(x)
        hips_y = J[[JI["left_hip"], JI["right_hip"]]][:, 1].mean()
        neck_y = J[JI["neck"]][1] - 0.01
        sh_x, el_x, wr_x = (abs(J[JI[f"left_{k}"]][0]) for k in ("shoulder", "elbow", "wrist"))
        knee_y, ankle_y = J[JI["left_knee"]][1], J[JI["left_ankle"]][1]
        w = lambda names: W[:, [JI[k] for k in names]].sum(1)  # noqa: E731
        arm = w([f"{side}_{k}" for side in ("left", "right") for k in ("shoulder", "elbow", "wrist", "hand")])
        head = w(["head", "neck"])
        legs = w([f"{side}_{k}" for side in ("left", "right") for k in ("hip", "knee", "ankle", "foot")])
        front = np.clip(n[:, 2], 0, 1)
        self.front = front
        self.side_back = np.clip(1.0 - n[:, 2], 0, 1)
        self.chest_y = J[JI["spine3"]][1]
        e = 0.01  # soft edges of garment borders, metres

        self.top_cov = np.zeros(len(v))
        if s.top is not None:
            t = s.top
            hem_y = hips_y + t.hem_above_hips
            arm_frac = (ax - sh_x) / (wr_x - sh_x)
            cov = _smoothstep(hem_y - e, hem_y + e, y) * (1 - _smoothstep(neck_y - e, neck_y + e, y))
            cov = np.where(arm > 0.5, (1 - _smoothstep(t.sleeve - 0.03, t.sleeve + 0.03, arm_frac))
                           * (y > hem_y - 0.05), cov)
            cov *= 1 - _smoothstep(0.3, 0.6, head) * (arm < 0.5)
            if t.open_front > 0:
                open_w = t.open_front * np.clip((neck_y - y) / max(neck_y - hem_y, 1e-3), 0.15, 1.0)
                in_front = (z > J[JI["spine3"]][2]) & (arm < 0.5)
                cov *= np.where(in_front, _smoothstep(open_w - e, open_w + e, ax), 1.0)
            self.top_cov = cov * (legs < 0.6)
        self.pants_cov = np.zeros(len(v))
        if s.pants is not None:
            p = s.pants
            waist = hips_y + p.waist_above_hips
            frac = (hips_y - y) / (hips_y - ankle_y)
            self.pants_cov = (1 - _smoothstep(waist - e, waist + e, y)) * (1 - _smoothstep(p.length - 0.02, p.length + 0.02, frac))
            self.pants_cov *= (arm < 0.5) * (y < waist + 0.02)
        # Folds at elbows and knees: bumps around the joint times a ripple along the limb.
        self.elbow_bump = np.stack([np.exp(-((ax - el_x) / 0.06) ** 2) * (arm > 0.3) * (np.sign(x) == sgn)
                                    for sgn in (1, -1)])
        self.elbow_ripple = 0.5 + 0.5 * np.cos(2 * np.pi * (ax - el_x) / s.wrinkles.wavelength)
        self.knee_bump = np.stack([np.exp(-((y - knee_y) / 0.07) ** 2) * (legs > 0.5) * (np.sign(x) == sgn)
                                   for sgn in (1, -1)])
        self.knee_ripple = 0.5 + 0.5 * np.cos(2 * np.pi * (y - knee_y) / s.wrinkles.wavelength)
        # Soft tissue: belly (front, between hips and spine2) and biceps (front of the upper arm).
        yc = (hips_y + J[JI["spine2"]][1]) / 2
        self.belly = np.exp(-(x / 0.09) ** 2 - ((y - yc) / 0.09) ** 2) * front * (arm < 0.5)
        mid = (sh_x + el_x) / 2
        self.biceps = np.stack([np.exp(-((ax - mid) / 0.05) ** 2) * front * (arm > 0.5) * (np.sign(x) == sgn)
                                for sgn in (1, -1)])
        # Scanner holes: armpits and soles.
        pits = [np.array([sgn * (sh_x - 0.03), J[JI["left_shoulder"]][1] - 0.08, J[JI["left_shoulder"]][2]])
                for sgn in (1, -1)]
        self.hole_mask = (np.min([np.linalg.norm(v - p, axis=1) for p in pits], axis=0) < 0.045) | \
                         ((n[:, 1] < -0.6) & (y < ankle_y + 0.01))
        # Leg radii for the skirt, measured on the rest body.
        hip, knee = J[JI["left_hip"]], J[JI["left_knee"]]
        axis = (knee - hip) / np.linalg.norm(knee - hip)
        rel = v - hip
        tpar = rel @ axis / np.linalg.norm(knee - hip)
        radial = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
        thigh = W[:, JI["left_hip"]] > 0.7
        self.r_thigh = float(np.median(radial[thigh & (tpar > 0.15) & (tpar < 0.35)]))
        self.r_knee = float(np.median(radial[thigh & (tpar > 0.75) & (tpar < 0.95)]))
        # Half-widths of the torso at the waistband and at the hip joints: the skirt starts inside
        # the body at the waist and reaches the thighs' hull at the hips, so it has no ledge.
        trunk = (arm < 0.3) & (head < 0.3)
        waist_y = hips_y + (s.skirt.waist_above_hips if s.skirt is not None else 0.1)
        near = lambda yy: trunk & (np.abs(y - yy) < 0.01)  # noqa: E731
        self.hip_x = abs(float(hip[0]))
        self.waist_half_width = float(ax[near(waist_y)].max()) if near(waist_y).any() else self.hip_x
        self.hips_half_width = float(ax[near(hips_y)].max()) if near(hips_y).any() else self.hip_x + self.r_thigh

    # -- posing -----------------------------------------------------------------------------------
    def pose(self, pose: np.ndarray, trans: np.ndarray | None = None,
             history: list[np.ndarray] | None = None, fps: float = 30.0) -> "PosedSubject":
        """``history``: posed pelvis positions of the previous frames (dynamic subjects)."""
        pb = pose_body(self.body, pose, self.betas, trans)
        verts, joints = pb.vertices[0], pb.joints[0]
        feat = pose_features(pose, joints, history, fps)
        s = self.subject
        t = np.zeros(len(verts))
        if s.top is not None:
            lift = float(np.mean(feat.arm_lift))
            drape = s.top.drape * np.maximum(0.0, self.chest_y - self.rest_vertices[:, 1]) * self.front
            t += self.top_cov * (s.top.ease + s.top.ease_arm_raise * lift * self.side_back + drape)
        if s.pants is not None:
            t += self.pants_cov * s.pants.ease
        flex_e = np.clip(feat.elbow_flex / 2.0, 0, 1)
        flex_k = np.clip(feat.knee_flex / 2.0, 0, 1)
        covered = np.clip(self.top_cov + self.pants_cov, 0, 1)
        t += s.wrinkles.elbows * (flex_e @ self.elbow_bump) * self.elbow_ripple * covered
        t += s.wrinkles.knees * (flex_k @ self.knee_bump) * self.knee_ripple * covered
        bend = np.clip(feat.spine_flex / 0.6, -0.5, 1.0)
        jiggle = np.clip(s.soft.jiggle * feat.pelvis_accel, -0.02, 0.02)
        t += (s.soft.belly * bend + jiggle) * self.belly
        t += s.soft.biceps * (np.clip(feat.elbow_flex / 2.2, 0, 1) @ self.biceps)
        return PosedSubject(self, verts, joints, pb.transforms[0], t, feat)


class PosedSubject:
    """The clothed subject in one pose; ``sdf(points)`` is its signed distance (metres)."""

    def __init__(self, owner: ClothedSubject, vertices: np.ndarray, joints: np.ndarray,
                 transforms: np.ndarray, thickness: np.ndarray, features: PoseFeatures) -> None:
        self.owner, self.vertices, self.joints = owner, vertices, joints
        self.transforms, self.thickness, self.features = transforms, thickness, features
        self.faces = owner.body.faces
        self._skirt_setup()

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        pad = float(self.thickness.max()) + 0.02
        lo, hi = self.vertices.min(0) - pad, self.vertices.max(0) + pad
        if self.owner.subject.skirt is not None:
            k = self.owner.subject.skirt
            r = k.ease + k.flare * 1.0 + self.owner.r_thigh + 0.05
            c = self.joints[0]
            lo = np.minimum(lo, c - r)
            hi = np.maximum(hi, c + r)
        return lo, hi

    def body_sdf(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance to the posed body, closest face, closest point (exact, winding-number sign)."""
        from training.data.sampling import signed_distance
        return signed_distance(points, self.vertices, self.faces)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        S, I, C = self.body_sdf(points)
        tri = self.vertices[self.faces[I]]
        bary = barycentric(C, tri)
        d = S - np.einsum("nk,nk->n", bary, self.thickness[self.faces[I]])
        if self.owner.subject.skirt is not None:
            d = np.minimum(d, self.skirt_sdf(points))
        return d

    # -- the skirt ---------------------------------------------------------------------------------
    def _skirt_setup(self) -> None:
        k = self.owner.subject.skirt
        if k is None:
            return
        R = self.transforms[0, :3, :3]  # pelvis orientation (the pelvis' world rotation)
        o = self.joints[0]
        loc = lambda j: R.T @ (self.joints[JI[j]] - o)  # noqa: E731
        self._R, self._o = R, o
        self._legs = [(loc(f"{s}_hip"), loc(f"{s}_knee"), loc(f"{s}_ankle")) for s in ("left", "right")]
        hips_y = float(np.mean([leg[0][1] for leg in self._legs]))
        self._hips_y = hips_y
        self._waist_y = hips_y + k.waist_above_hips

        def along(leg, frac):
            hip, knee, ankle = leg
            return hip + frac * (knee - hip) if frac <= 1 else knee + (frac - 1) * (ankle - knee)
        self._hem_y = float(np.mean([along(leg, k.hem)[1] for leg in self._legs]))
        f = self.features
        self._fold_phase = 2.0 * float(f.hip_flex[0] - f.hip_flex[1])

    def _leg_center(self, leg, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) xz centre of the leg at heights ``y`` (pelvis frame) and the leg radius there."""
        hip, knee, ankle = leg
        o = self.owner
        d1 = max(hip[1] - knee[1], 0.05)
        d2 = max(knee[1] - ankle[1], 0.05)
        t1 = np.clip((hip[1] - y) / d1, 0, 1)
        t2 = np.clip((knee[1] - y) / d2, 0, 1)
        on_thigh = y >= knee[1]
        c = np.where(on_thigh[:, None], hip[None] + t1[:, None] * (knee - hip)[None],
                     knee[None] + t2[:, None] * (ankle - knee)[None])
        r = np.where(on_thigh, o.r_thigh + t1 * (o.r_knee - o.r_thigh), o.r_knee * (1 - 0.3 * t2))
        # Above the hip joints the skirt closes in to the waistband, just inside the body there.
        up = np.clip((y - hip[1]) / max(self._waist_y - hip[1], 1e-3), 0, 1)
        r_hips = max(o.hips_half_width - o.hip_x, o.r_thigh)
        r_waist = max(o.waist_half_width - o.hip_x - 0.01, 0.005)
        r = np.where(y > hip[1], r_hips + up * (r_waist - r_hips), r)
        return c[:, [0, 2]], r

    def skirt_sdf(self, points: np.ndarray) -> np.ndarray:
        k = self.owner.subject.skirt
        q = (np.asarray(points) - self._o) @ self._R  # pelvis frame
        y = q[:, 1]
        (ca, ra), (cb, rb) = (self._leg_center(leg, y) for leg in self._legs)
        drop = np.maximum(self._waist_y - y, 0.0)
        below_hips = np.maximum(self._hips_y - y, 0.0)
        grow = k.ease * np.clip(drop / max(self._waist_y - self._hips_y, 1e-3), 0, 1) + k.flare * below_hips
        ra, rb = ra + grow, rb + grow
        d = _uneven_capsule(q[:, [0, 2]], ca, cb, ra, rb)
        mid = (ca + cb) / 2
        theta = np.arctan2(q[:, 2] - mid[:, 1], q[:, 0] - mid[:, 0])
        depth = np.clip(drop / max(self._waist_y - self._hem_y, 1e-3), 0, 1)
        d = d - k.fold_depth * depth * np.sin(k.folds * theta + self._fold_phase)
        return np.maximum(d, np.maximum(y - self._waist_y, self._hem_y - y))


def _uneven_capsule(p: np.ndarray, a: np.ndarray, b: np.ndarray, ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """2D signed distance to the convex hull of circles (a, ra) and (b, rb), per point; all (N, ...)."""
    ab = b - a
    h = np.linalg.norm(ab, axis=1)
    # One circle inside the other (or centres together): distance to the bigger one.
    contained = h <= np.abs(ra - rb) + 1e-9
    u = ab / np.maximum(h, 1e-9)[:, None]
    perp = np.stack([-u[:, 1], u[:, 0]], axis=1)
    rel = p - a
    px = np.abs((rel * perp).sum(1))
    py = (rel * u).sum(1)
    hs = np.maximum(h, 1e-9)
    sb = (ra - rb) / hs
    ca = np.sqrt(np.clip(1 - sb * sb, 0, 1))
    kk = -sb * px + ca * py
    d_a = np.hypot(px, py) - ra
    d_b = np.hypot(px, py - h) - rb
    d_mid = ca * px + sb * py - ra
    d = np.where(kk < 0, d_a, np.where(kk > ca * h, d_b, d_mid))
    big = np.where((ra >= rb)[:, None], a, b)
    d_big = np.linalg.norm(p - big, axis=1) - np.maximum(ra, rb)
    return np.where(contained, d_big, d)
