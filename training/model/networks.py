"""The Neural-GIF model in torch: f_w -> un-posing -> f_def -> f_CSDF, and f_norm (Sec. 3.1-3.3).

Every tensor carries a leading frame axis F (one pose per frame) and a point axis P, so a
training batch of several scans and a single runtime frame run through the same code. The
per-frame constants are what ``runtime.body`` computes when it poses the body (bone transforms
B_i, posed and rest joints, the pose), so training and runtime pose a body with one piece of code.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from runtime.skeleton import NUM_JOINTS, PARENTS_ARRAY
from training.model.config import MLPConfig, ModelConfig


@dataclass
class Frames:
    """Per-frame constants of F poses (float32 tensors)."""

    transforms: Tensor
    """(F, 24, 4, 4) B_i: rest (shaped T-pose) -> posed, translation included."""
    joints: Tensor
    """(F, 24, 3) posed joints."""
    rest_joints: Tensor
    """(F, 24, 3) joints of the shaped rest pose."""
    pose: Tensor
    """(F, 24, 3) local axis-angle, SMPL order."""
    betas: Tensor | None = None
    """(F, B) shape coefficients, for multi-subject models."""

    def index(self, idx: Tensor) -> "Frames":
        """The frames at ``idx`` (K,) -> K frames."""
        return Frames(self.transforms[idx], self.joints[idx], self.rest_joints[idx], self.pose[idx],
                      None if self.betas is None else self.betas[idx])

    def to(self, device) -> "Frames":
        return Frames(*(None if t is None else t.to(device) for t in
                        (self.transforms, self.joints, self.rest_joints, self.pose, self.betas)))


def encoding_dim(freqs: int) -> int:
    """Width of :func:`positional_encoding` of a 3D point."""
    return 3 + 6 * freqs


def positional_encoding(x: Tensor, freqs: int) -> Tensor:
    """(..., 3) -> (..., 3 + 6 * freqs): the point and sin/cos of 2^k pi x, k < freqs."""
    if freqs == 0:
        return x
    scales = torch.pi * 2.0 ** torch.arange(freqs, dtype=x.dtype, device=x.device)
    xs = (x[..., None, :] * scales[:, None]).flatten(-2)  # (..., freqs * 3)
    return torch.cat([x, torch.sin(xs), torch.cos(xs)], dim=-1)


def joint_distances(points: Tensor, joints: Tensor, mode: str = "l1") -> Tensor:
    """(F, P, 3) points, (F, 24, 3) joints -> (F, P, 24) distances: ``l1`` L1-normalised (as the
    official code), ``metres`` as they are."""
    d = torch.sqrt(((points[:, :, None, :] - joints[:, None, :, :]) ** 2).sum(-1) + 1e-12)
    return d / d.sum(-1, keepdim=True) if mode == "l1" else d


_PARENT_INDEX = torch.tensor([max(p, 0) for p in PARENTS_ARRAY.tolist()])
"""Each joint's parent, the pelvis its own."""


def bone_distances(points: Tensor, joints: Tensor) -> Tensor:
    """(F, P, 3) points, (F, 24, 3) joints -> (F, P, 24) distance to each bone: the segment from
    joint i's parent to joint i (for the pelvis, the joint itself)."""
    a, b = joints[:, _PARENT_INDEX.to(joints.device)], joints  # (F, 24, 3): the pelvis' segment has a == b
    ab = b - a
    t = ((points[:, :, None] - a[:, None]) * ab[:, None]).sum(-1) / ((ab * ab).sum(-1)[:, None] + 1e-12)
    closest = a[:, None] + t.clamp(0.0, 1.0)[..., None] * ab[:, None]
    return torch.sqrt(((points[:, :, None] - closest) ** 2).sum(-1) + 1e-12)


def _joint_bones() -> Tensor:
    """(24, 24) bool: bone b (from joint b's parent to b) touches joint j: b == j or b is a child of j."""
    m = torch.eye(NUM_JOINTS, dtype=torch.bool)
    for b, p in enumerate(PARENTS_ARRAY):
        if p >= 0:
            m[p, b] = True
    return m


JOINT_BONES = _joint_bones()


def joint_region_distances(points: Tensor, joints: Tensor) -> Tensor:
    """(F, P, 24) distance from each point to the bones that touch joint j (the one into j and
    those out of it): the part of the skeleton that joint j's skinning weights cover."""
    d = bone_distances(points, joints)  # (F, P, 24 bones)
    far = (~JOINT_BONES.to(d.device)).float() * 1e3  # (24 joints, 24 bones)
    return (d[..., None, :] + far).min(-1).values


def inverse_3x3(m: Tensor) -> Tensor:
    """(..., 3, 3) -> inverse by the adjugate (exports to plain ONNX ops; no Inverse op needed)."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    co = torch.stack([e * i - f * h, c * h - b * i, b * f - c * e,
                      f * g - d * i, a * i - c * g, c * d - a * f,
                      d * h - e * g, b * g - a * h, a * e - b * d], dim=-1)
    det = a * co[..., 0] + b * co[..., 3] + c * co[..., 6]
    # A blend of very different rotations can be near singular; keep the sign, bound the size.
    sign = torch.where(det < 0, -1.0, 1.0)
    det = torch.where(det.abs() < 1e-6, sign * 1e-6, det)
    return (co / det[..., None]).unflatten(-1, (3, 3))


def _with_const(layer: nn.Linear, h: Tensor, const: Tensor) -> Tensor:
    """``layer(cat([h, const per point]))`` for h (F, P, n) and const (F, C), the layer's last C
    input columns: const's share once per frame, broadcast over the points. The share and the bias
    are computed and added in float32 also under autocast (bf16), so the sum is rounded no more
    than the single product over the concatenation would be."""
    n = h.shape[-1]
    W = layer.weight
    dt = torch.promote_types(W.dtype, torch.float32)  # float32 under bf16 autocast; float64 stays float64
    with torch.autocast(device_type=h.device.type, enabled=False):
        share = torch.nn.functional.linear(const.to(dt), W[:, n:].to(dt),
                                           None if layer.bias is None else layer.bias.to(dt))
    return torch.nn.functional.linear(h, W[:, :n]) + share[:, None, :]


class MLP(nn.Module):
    """Linear layers with an activation between them and optional input skips; linear output."""

    def __init__(self, n_in: int, n_out: int, cfg: MLPConfig, out_scale: float = 1.0, n_cond: int = 0,
                 cond_cfg: MLPConfig | None = None) -> None:
        """``n_cond`` > 0: a per-frame condition (F, n_cond) modulates every hidden layer (FiLM): a
        small network ``film`` of it (``cond_cfg``) gives layer k a shift beta_k added before the
        activation and a gain 1 + gamma_k after it, the same for every point of a frame. Its output
        starts at zero, so the network starts as the unmodulated one."""
        super().__init__()
        self.skips = set(cfg.skips)
        layers, width = [], n_in
        for k in range(cfg.depth):
            layers.append(nn.Linear(width + (n_in if k in self.skips and k > 0 else 0), cfg.width))
            width = cfg.width
        self.hidden = nn.ModuleList(layers)
        self.out = nn.Linear(width, n_out)
        if out_scale != 1.0:
            with torch.no_grad():
                self.out.weight.mul_(out_scale)
                self.out.bias.zero_()
        self.width = cfg.width
        self.film = MLP(n_cond, 2 * cfg.depth * cfg.width, cond_cfg or MLPConfig(width=128, depth=1), out_scale=0.0) \
            if n_cond else None
        if cfg.activation == "leaky_relu":
            self.act = nn.LeakyReLU(cfg.negative_slope)
        elif cfg.activation == "relu":
            self.act = nn.ReLU()
        elif cfg.activation == "softplus":
            self.act = nn.Softplus(beta=100)
        else:
            raise ValueError(f"activation: expected leaky_relu, relu or softplus, got {cfg.activation!r}")

    def modulation(self, cond: Tensor) -> tuple[Tensor, Tensor]:
        """(F, n_cond) -> gains 1 + gamma and shifts beta, each (F, depth, width). In float32 even
        under autocast: bf16 cannot tell a gain of 1.003 from 1, and the export applies it exactly."""
        with torch.autocast(cond.device.type, enabled=False):
            m = self.film(cond.to(self.film.out.weight.dtype)).unflatten(-1, (len(self.hidden), 2, self.width))
        return 1.0 + m[..., 0, :], m[..., 1, :]

    def forward(self, x: Tensor, cond: Tensor | None = None, const: Tensor | None = None) -> Tensor:
        """``x`` (..., n_in); with ``film``, ``cond`` (F, n_cond) and ``x`` (F, P, n_in). ``const``
        (F, C): the last C of the n_in inputs, the same for every point of a frame, given once per
        frame (``x`` (F, P, n_in - C) then): their share of the first layer (and of a skip) is
        computed once per frame and added like a bias, as the exported graph does, instead of for
        every point."""
        if const is not None:
            if x.dim() != 3 or const.dim() != 2 or const.shape[0] != x.shape[0]:
                raise ValueError(f"per-frame inputs take x (F, P, n) and const (F, C); got {tuple(x.shape)} "
                                 f"and {tuple(const.shape)}")
            if self.film is not None:  # the modulated product takes the inputs whole
                x, const = torch.cat([x, const[:, None, :].expand(-1, x.shape[1], -1)], dim=-1), None
        if self.film is not None:
            if cond is None:
                raise RuntimeError("this network is modulated by the frame's pose; pass cond")
            if x.dim() != 3 or cond.dim() != 2 or cond.shape[0] != x.shape[0]:
                raise ValueError(f"a modulated network takes x (F, P, n) and cond (F, n); got {tuple(x.shape)} "
                                 f"and {tuple(cond.shape)}")
            return self._modulated(x, *self.modulation(cond))
        h = x
        for k, layer in enumerate(self.hidden):
            if k in self.skips and k > 0:
                h = torch.cat([h, x], dim=-1)
            h = self.act(layer(h) if const is None or (k > 0 and k not in self.skips) else _with_const(layer, h, const))
        return self.out(h)

    def _modulated(self, x: Tensor, gain: Tensor, shift: Tensor) -> Tensor:
        """act(W_k h + b_k + beta_k) * (1 + gamma_k) per layer, as one batched product per frame: the
        shift joins the bias and the gain scales the next layer's weight columns (as the export does),
        so no elementwise pass over the points is added."""
        h, prev = x, None
        for k, layer in enumerate(self.hidden):
            W = layer.weight[None].expand(h.shape[0], -1, -1)  # (F, out, in)
            if k > 0:
                scale = prev
                if k in self.skips:  # the input's columns are not scaled
                    h = torch.cat([h, x], dim=-1)
                    scale = torch.cat([prev, prev.new_ones(prev.shape[0], x.shape[-1])], -1)
                W = W * scale[:, None, :]
            h = self.act(torch.baddbmm((layer.bias + shift[:, k])[:, None, :], h, W.transpose(1, 2)))
            prev = gain[:, k]
        W = self.out.weight[None] * prev[:, None, :]
        return torch.baddbmm(self.out.bias.expand(h.shape[0], 1, -1), h, W.transpose(1, 2))


def rotation_minus_identity(aa: Tensor) -> Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) R - I (Rodrigues: sin t / t K + (1 - cos t) / t^2 K^2, the
    series terms near 0 keeping it smooth), without subtracting the identity from R (which loses
    float32 digits on the diagonal at small angles)."""
    t2 = (aa * aa).sum(-1, keepdim=True)[..., None]  # (..., 1, 1) angle^2
    t = torch.sqrt(t2 + 1e-12)
    small = t2 < 1e-8
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)  # sin t / t
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / (t2 + 1e-12))  # (1 - cos t) / t^2
    x, y, z = aa[..., 0], aa[..., 1], aa[..., 2]
    o = torch.zeros_like(x)
    K = torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).unflatten(-1, (3, 3))
    return a * K + b * (K @ K)


THETA_ENCODINGS = ("axis_angle", "rotation_matrix")
"""``model.theta_encoding``: how ``full_pose`` gives the whole pose (72 or 216 values)."""


def theta_features(theta: Tensor, encoding: str) -> Tensor:
    """(..., 24, 3) pose -> (..., 72) or (..., 216): ``full_pose``'s share of the pose features."""
    if encoding == "rotation_matrix":
        return rotation_minus_identity(theta).flatten(-3)
    return theta.flatten(-2)


def theta_dim(encoding: str) -> int:
    return (9 if encoding == "rotation_matrix" else 3) * NUM_JOINTS


SKINNING_KINDS = ("learned", "nearest_body", "residual")
"""``model.skinning``: f_w alone (the paper), the nearest body vertex's weights (Table 2's ablation
(a)), or f_w refining those (ours)."""

NETWORKS = ("weights", "deform", "sdf", "normal", "shape")
"""The sub-network names stages refer to: f_w, f_def, f_CSDF, f_norm, f_def-beta."""


class NeuralGIF(nn.Module):
    """The four networks and the un-posing between them; see the module docstring."""

    def __init__(self, cfg: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        if cfg.skinning not in SKINNING_KINDS:
            raise ValueError(f"model.skinning: expected one of {', '.join(SKINNING_KINDS)}, got {cfg.skinning!r}")
        if not (0.0 < cfg.prior_floor < 1.0):
            raise ValueError(f"model.prior_floor: expected a number between 0 and 1, got {cfg.prior_floor!r}")
        if not (0.0 <= cfg.contact_radius <= 0.5):
            raise ValueError(f"model.contact_radius: expected metres in [0, 0.5], got {cfg.contact_radius!r}")
        if not (0.0 <= cfg.contact_margin <= 0.5):
            raise ValueError(f"model.contact_margin: expected metres in [0, 0.5], got {cfg.contact_margin!r}")
        if cfg.contact_margin > 0 and not cfg.contact_radius > 0:
            raise ValueError("model.contact_margin: needs model.contact_radius above 0 (it widens the contact "
                             "the radius defines)")
        if cfg.contact_radius > 0 and cfg.skinning == "learned":
            raise ValueError("model.contact_radius: needs skinning 'residual' or 'nearest_body' (the second skinning "
                             "is a second body vertex's weights)")
        if cfg.theta_encoding not in THETA_ENCODINGS:
            raise ValueError(f"model.theta_encoding: expected one of {', '.join(THETA_ENCODINGS)}, "
                             f"got {cfg.theta_encoding!r}")
        if cfg.distances not in ("l1", "metres"):
            raise ValueError(f"model.distances: expected 'l1' or 'metres', got {cfg.distances!r}")
        self.cfg = cfg
        J = NUM_JOINTS
        # w o theta, distances, theta (as theta_encoding says), betas
        feat = 3 * J + J + (theta_dim(cfg.theta_encoding) if cfg.full_pose else 0) + cfg.num_betas
        w_in = encoding_dim(cfg.weights_freqs) + J + (3 * J if cfg.bone_coordinates else 0) + cfg.num_betas
        # residual: f_w's logits are added to the log of the body prior and start at zero, so the
        # model starts from the nearest body vertex's weights and learns where to leave them
        self.f_w = None if cfg.skinning == "nearest_body" else \
            MLP(w_in, J, cfg.weights_net, out_scale=0.0 if cfg.skinning == "residual" else 1.0)
        # pose modulation: the frame's pose (and betas) gives f_def, f_CSDF and f_norm per-layer gains and shifts
        cond = dict(n_cond=self.condition_dim, cond_cfg=cfg.modulation_net) if cfg.pose_modulation else {}
        self.f_def = MLP(encoding_dim(cfg.deform_freqs) + feat, 3, cfg.deform_net, out_scale=0.1, **cond) \
            if cfg.displacement else None
        self.f_csdf = MLP(encoding_dim(cfg.sdf_freqs) + feat, 1, cfg.sdf_net, **cond)
        self.f_norm = MLP(encoding_dim(cfg.normal_freqs) + feat, 3, cfg.normal_net, **cond)
        # f_def-beta (Sec. 3.4, Eq. 6): a shape-dependent offset, for multi-subject models
        self.f_shape = MLP(encoding_dim(cfg.shape_freqs) + cfg.num_betas, 3, cfg.shape_net, out_scale=0.1) \
            if cfg.num_betas else None
        # Radius around each bone that holds the whole clothed surface (fitted to the training scans
        # after training, see fit_bone_radii); 100 m until then, which bounds nothing.
        self.register_buffer("bone_radii", torch.full((J,), 100.0))

    @property
    def condition_dim(self) -> int:
        """Width of :meth:`condition`: the pose theta (72) and the betas."""
        return 3 * NUM_JOINTS + self.cfg.num_betas

    def pose_theta(self, frames: Frames) -> Tensor:
        """(F, 24, 3) the pose the networks see: the root's rotation zeroed unless ``pose_root``."""
        theta = frames.pose
        if not self.cfg.pose_root:
            theta = torch.cat([torch.zeros_like(theta[:, :1]), theta[:, 1:]], dim=1)
        return theta

    def condition(self, frames: Frames) -> Tensor:
        """(F, condition_dim) what ``pose_modulation`` modulates by: theta (the root zeroed unless
        ``pose_root``) and the betas."""
        parts = [self.pose_theta(frames).flatten(1)]
        if self.cfg.num_betas:
            parts.append(self._betas(frames, 1)[:, 0])
        return torch.cat(parts, dim=-1)

    def networks(self) -> dict[str, nn.Module]:
        """Name -> sub-network, for the ones this configuration has."""
        nets = {"weights": self.f_w, "deform": self.f_def, "sdf": self.f_csdf, "normal": self.f_norm,
                "shape": self.f_shape}
        return {k: v for k, v in nets.items() if v is not None}

    # -- Sec. 3.1: canonical mapping -----------------------------------------------------------
    @property
    def takes_prior(self) -> bool:
        """f_w refines the nearest body vertex's weights (``skinning="residual"``): pass ``prior``."""
        return self.cfg.skinning == "residual"

    def blend_weights(self, points: Tensor, frames: Frames, prior: Tensor | None = None) -> Tensor:
        """(F, P, 3) posed points -> (F, P, 24) blend weights from f_w (Eq. 1); with
        ``skinning="residual"``, softmax(f_w + log(prior + prior_floor)), ``prior`` (F, P, 24) the
        skinning weights of each point's nearest posed body vertex."""
        if self.f_w is None:
            raise RuntimeError("this model copies its weights from the nearest body vertex; pass point_weights")
        if self.takes_prior and prior is None:
            raise RuntimeError("this model refines the nearest body vertex's weights; pass prior")
        B0 = frames.transforms[:, 0]
        # The point in the pelvis' rest frame: global position and heading do not change the answer.
        local = torch.einsum("fji,fpj->fpi", B0[:, :3, :3], points - B0[:, None, :3, 3]) - frames.rest_joints[:, None, 0]
        parts = [positional_encoding(local / self.cfg.coordinate_scale, self.cfg.weights_freqs),
                 joint_distances(points, frames.joints, self.cfg.distances)]
        if self.cfg.bone_coordinates:
            R, t = frames.transforms[:, :, :3, :3], frames.transforms[:, :, :3, 3]
            # B_i^-1 p = R_i^T (p - t_i), relative to rest joint i: what stays put while the point moves
            # with bone i. As one product of the points with the 24 R_i^T side by side, (F, P, 3) x
            # (F, 3, 72), less each bone's constant: ten times faster than 24 products of 3 x 3 per point.
            F = R.shape[0]
            M = R.permute(0, 2, 1, 3).reshape(F, 3, 3 * NUM_JOINTS)  # M[f, k, 3 j + i] = R[f, j, k, i]
            c = torch.einsum("fjki,fjk->fji", R, t) + frames.rest_joints  # (F, 24, 3)
            parts.append(torch.bmm(points, M) - c.reshape(F, 1, 3 * NUM_JOINTS))
        if self.cfg.num_betas:
            parts.append(self._betas(frames, points.shape[1]))
        logits = self._run(self.f_w, torch.cat(parts, dim=-1))
        if self.takes_prior:
            logits = logits + torch.log(prior + self.cfg.prior_floor)
        return torch.softmax(logits, dim=-1)

    def _betas(self, frames: Frames, n: int) -> Tensor:
        """(F, P, num_betas): each frame's betas for its points."""
        if frames.betas is None:
            raise ValueError("betas: this model takes body shape; the frames carry none")
        b = frames.betas[:, :self.cfg.num_betas]
        if b.shape[1] < self.cfg.num_betas:  # fewer coefficients given: the rest are 0
            b = torch.nn.functional.pad(b, (0, self.cfg.num_betas - b.shape[1]))
        return b[:, None, :].expand(-1, n, -1)

    @staticmethod
    def blended_transforms(weights: Tensor, frames: Frames) -> Tensor:
        """(F, P, 24) weights -> (F, P, 3, 4) sum_i w_i B_i (top three rows)."""
        B = frames.transforms[:, :, :3, :].flatten(-2)  # (F, 24, 12)
        return torch.bmm(weights, B).unflatten(-1, (3, 4))

    def unpose(self, points: Tensor, weights: Tensor, frames: Frames) -> tuple[Tensor, Tensor]:
        """p_bar = (sum_i w_i B_i)^-1 p (Eq. 2). Returns p_bar (F, P, 3) and the blend (F, P, 3, 4)."""
        T = self.blended_transforms(weights, frames)
        inv = inverse_3x3(T[..., :3])
        return torch.einsum("fpij,fpj->fpi", inv, points - T[..., 3]), T

    # -- Sec. 3.2-3.3: displacement, canonical SDF, normals ------------------------------------
    def pose_features(self, canonical: Tensor, weights: Tensor, frames: Frames, posed: Tensor
                      ) -> tuple[Tensor, Tensor | None]:
        """What f_def, f_CSDF and f_norm are conditioned on, after the encoded point: per point
        (F, P, 96) [w o theta (72), joint distances (24)], and per frame (F, C) or None [theta (with
        ``full_pose``: 72 or 216 values, as ``theta_encoding`` says), betas], the networks' last
        inputs (:meth:`MLP.forward`'s ``const``)."""
        theta = self.pose_theta(frames)
        wt = (weights[..., None] * theta[:, None]).flatten(-2)  # (F, P, 72)
        dist = joint_distances(canonical, frames.rest_joints, self.cfg.distances) if self.cfg.canonical_distances \
            else joint_distances(posed, frames.joints, self.cfg.distances)
        const = []
        if self.cfg.full_pose:
            const.append(theta_features(theta, self.cfg.theta_encoding))
        if self.cfg.num_betas:
            const.append(self._betas(frames, 1)[:, 0])
        return torch.cat([wt, dist], dim=-1), (torch.cat(const, dim=-1) if const else None)

    def _encode(self, p: Tensor, frames: Frames, freqs: int) -> Tensor:
        return positional_encoding((p - frames.rest_joints[:, None, 0]) / self.cfg.coordinate_scale, freqs)

    def _run(self, net: nn.Module, x: Tensor, frames: Frames | None = None, const: Tensor | None = None) -> Tensor:
        """A sub-network, in reduced precision when ``autocast_dtype`` is set; the geometry
        around the networks (un-posing, encodings) always stays in float32. ``frames``: the
        network's pose modulation reads them (when it has one); ``const``: its per-frame inputs."""
        cond = self.condition(frames) if getattr(net, "film", None) is not None else None
        if self.autocast_dtype is None:
            return net(x, cond, const)
        with torch.autocast(device_type=x.device.type, dtype=self.autocast_dtype):
            return net(x, cond, const).float()

    autocast_dtype: torch.dtype | None = None
    """Set by the trainer (bf16 on CPUs with AMX or AVX-512 BF16); None runs everything in float32."""

    def bone_bound(self, points: Tensor, frames: Frames) -> Tensor:
        """(F, P) a lower bound of the signed distance: every surface point lies within
        ``bone_radii[j]`` of joint j's bones for the joint j that its skin belongs to, so a point
        farther than that from every joint's bones is outside, by at least the excess."""
        return (joint_region_distances(points, frames.joints) - self.bone_radii).min(-1).values

    def forward(self, points: Tensor, frames: Frames, point_weights: Tensor | None = None,
                prior: Tensor | None = None, with_normals: bool = False, with_sdf: bool = True, displacement: bool = True,
                bounded: bool = False) -> dict[str, Tensor]:
        """Posed points (F, P, 3) -> ``sdf`` (F, P), ``weights`` (F, P, 24), ``canonical`` p_bar,
        ``offset`` dp (F, P, 3) and, with ``with_normals``, posed unit ``normals`` (F, P, 3).

        ``point_weights`` (F, P, 24) replaces f_w (the nearest-body ablation); ``prior`` (F, P, 24) is
        what f_w refines with ``skinning="residual"`` (:meth:`blend_weights`); ``displacement``
        False skips f_def (stage ii, before it trains); ``bounded`` raises the SDF to the bones'
        lower bound (:meth:`bone_bound`), which removes stray surface far from the body (the
        exported graph has it on; training supervises the networks' own output)."""
        w = self.blend_weights(points, frames, prior) if point_weights is None else point_weights
        p_bar, T = self.unpose(points, w, frames)
        feat = self.pose_features(p_bar, w, frames, points)
        per_point, const = feat
        if self.f_def is not None and displacement:
            x = torch.cat([self._encode(p_bar, frames, self.cfg.deform_freqs), per_point], -1)
            dp = self.cfg.deform_scale * self._run(self.f_def, x, frames, const)
            p_c = p_bar + dp
        else:
            # No offset: p_c is p_bar itself. (Adding zeros_like(p_bar) would trace to a constant
            # of the example's shape and break the exported graph for any other point count.)
            dp, p_c = torch.zeros_like(p_bar), p_bar
        out = {"weights": w, "canonical": p_bar, "offset": dp}
        if self.f_shape is not None:  # Eq. 6: the shape offset, added before f_CSDF and f_norm
            x = torch.cat([self._encode(p_bar, frames, self.cfg.shape_freqs), self._betas(frames, p_bar.shape[1])], -1)
            dpb = self.cfg.shape_scale * self._run(self.f_shape, x)
            p_c = p_c + dpb
            out["shape_offset"] = dpb
        if with_sdf:
            x = torch.cat([self._encode(p_c, frames, self.cfg.sdf_freqs), per_point], -1)
            sdf = self._run(self.f_csdf, x, frames, const)[..., 0]
            out["sdf"] = torch.maximum(sdf, self.bone_bound(points, frames)) if bounded else sdf
        if with_normals:
            out["normals"] = self.posed_normals(p_c, feat, T, frames)
        return out

    def contact_forward(self, points: Tensor, frames: Frames, contact: Tensor | None,
                        contact_weights: Tensor | None, **kwargs) -> dict[str, Tensor]:
        """:meth:`forward` with the second skinning of the points in contact (``model.contact_radius``):
        where ``contact`` (F, P) is set, the point is also run with ``contact_weights`` (F, P, 24) as
        its body weights (``point_weights`` or ``prior``, as this model takes them; ``kwargs`` are
        :meth:`forward`'s), and ``sdf`` and ``normals`` come from the skinning of smaller signed
        distance; ``weights``, ``canonical`` and ``offset`` stay the first skinning's, and
        ``contact_offset`` (K, 3) holds the second's offsets (for the regulariser). Both skinnings go
        through the networks in one call (the contact points appended to each frame's). A model
        without ``contact_radius``, or no contact given, is :meth:`forward` itself."""
        if (not self.cfg.contact_radius > 0 or contact is None or contact_weights is None
                or not kwargs.get("with_sdf", True) or not bool(contact.any())):
            return self(points, frames, **kwargs)
        F, P = contact.shape
        counts = contact.sum(1)
        M = int(counts.max())
        # each frame's contact points first (stable, so in their order), padded to the longest frame's count
        order = torch.argsort((~contact).to(torch.int8), dim=1, stable=True)[:, :M]
        valid = torch.arange(M, device=points.device)[None] < counts[:, None]

        def take(t: Tensor) -> Tensor:
            return t.gather(1, order[..., None].expand(-1, -1, t.shape[-1]))

        kw = dict(kwargs)
        for key in ("point_weights", "prior"):
            if kw.get(key) is not None:
                kw[key] = torch.cat([kw[key], take(contact_weights)], 1)
        both = self(torch.cat([points, take(points)], 1), frames, **kw)
        r = {k: v[:, :P] for k, v in both.items()}
        rb = {k: v[:, P:] for k, v in both.items()}
        sa = r["sdf"].gather(1, order)
        second = valid & (rb["sdf"] < sa)
        r["sdf"] = r["sdf"].scatter(1, order, torch.where(second, rb["sdf"], sa))
        if "normals" in r:
            na = take(r["normals"])
            r["normals"] = r["normals"].scatter(1, order[..., None].expand_as(na),
                                                torch.where(second[..., None], rb["normals"], na))
        r["contact_offset"] = rb["offset"][valid]
        return r

    def posed_normals(self, p_c: Tensor, feat: tuple[Tensor, Tensor | None], T: Tensor, frames: Frames) -> Tensor:
        """n* = normalise(R_blend f_norm(...)) (Eq. 5), R_blend the rotation part of sum_i w_i B_i;
        ``feat`` as :meth:`pose_features` gives it."""
        per_point, const = feat
        n_c = self._run(self.f_norm, torch.cat([self._encode(p_c, frames, self.cfg.normal_freqs), per_point], -1),
                        frames, const)
        n = torch.einsum("fpij,fpj->fpi", T[..., :3], n_c)
        return n / torch.sqrt((n * n).sum(-1, keepdim=True) + 1e-12)


def fit_bone_radii(points: Tensor, joints: Tensor, owner: Tensor, safety: float = 0.02, floor: float = 0.04) -> Tensor:
    """(24,) for each joint j, the radius around j's bones that holds every surface point whose skin
    belongs to j (``owner``, e.g. the dominant joint of its nearest body vertex), over all scans, plus
    ``safety`` (metres) and at least ``floor``. ``points`` (F, P, 3), ``joints`` (F, 24, 3), ``owner`` (F, P)."""
    radii = torch.full((NUM_JOINTS,), floor)
    for f in range(points.shape[0]):
        d = joint_region_distances(points[f:f + 1], joints[f:f + 1])[0]  # (P, 24)
        own = owner[f]
        mine = d.gather(1, own[:, None])[:, 0]
        radii = torch.maximum(radii, torch.zeros(NUM_JOINTS).scatter_reduce(0, own, mine + safety, "amax"))
    return radii
