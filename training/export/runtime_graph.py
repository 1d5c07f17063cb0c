"""The exported form of a Neural-GIF model: the same function as ``NeuralGIF.forward`` for one
frame, rewritten so onnxruntime spends its time in matrix products instead of per-joint geometry.

The reference graph (``FieldGraph``) evaluates every point's coordinates in all 24 bone frames
(P x 24 x 3), the weighted pose (P x 72) and the bone bound over joint regions (P x 24 x 24),
then feeds them to the first layers. Everything in those features that is linear in the point or
in the blend weights is folded, once per call, into the first layer's weight matrix:

- ``B_i^-1 p - r_i`` (72 values) and the pelvis-frame point are affine in p: their share of the
  first layer of f_w is ``p @ A + a`` with A (3 x width), computed from the bone transforms;
- ``w o theta`` (72 values) is linear in w: its share is ``w @ M_theta`` with M_theta (24 x width);
- theta itself (``full_pose``) and the betas are the same for every point: their share is bias;
- joint distances come from one (P, 3) x (3, 24) product (``|q|^2 - 2 q.j + |j|^2``, points
  centred on the pelvis so float32 keeps its precision);
- the bone bound ``min_j min_{b touches j} (d_b - r_j)`` equals ``min_b (d_b - max(r_b, r_parent(b)))``,
  which needs the 24 segment distances only (P x 24 instead of P x 24 x 24);
- points are (P, 3) matrices, so every layer exports as one Gemm (with its activation fused by
  onnxruntime) instead of a batched MatMul plus Add.

The result matches the reference to float32 rounding (the export checks it against torch).
"""
from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from runtime.skeleton import NUM_JOINTS, PARENTS_ARRAY
from training.model.networks import MLP, NeuralGIF, inverse_3x3, theta_dim, theta_features

_PARENT = [max(int(p), 0) for p in PARENTS_ARRAY.tolist()]


def _sincos_matrix(freqs: int, scale: float) -> Tensor:
    """(3, 3 * freqs): u @ S = [2^k pi u_c / scale] in the order of ``positional_encoding`` (k major)."""
    s = torch.zeros(3, 3 * freqs)
    for k in range(freqs):
        for c in range(3):
            s[c, 3 * k + c] = torch.pi * 2.0 ** k / scale
    return s


def _distances(q: Tensor, centres: Tensor, mode: str) -> Tensor:
    """(P, 3) points, (24, 3) joints (same origin) -> (P, 24) distances (``metres`` or ``l1``)."""
    d2 = (q * q).sum(-1, keepdim=True) - 2.0 * q @ centres.T + (centres * centres).sum(-1)
    d = torch.sqrt(torch.clamp(d2, min=0.0) + 1e-12)
    return d / d.sum(-1, keepdim=True) if mode == "l1" else d


class _Layers(nn.Module):
    """An MLP's hidden layers after the first, and its output, as 2D Gemms."""

    def __init__(self, mlp: MLP) -> None:
        super().__init__()
        self.mlp = mlp

    def act(self, x: Tensor) -> Tensor:
        return self.mlp.act(x)

    def rest(self, h: Tensor, x_folded: dict[int, Tensor], gain: Tensor | None = None,
             shift: Tensor | None = None) -> Tensor:
        """``h`` after layer 0's activation -> the output; ``x_folded[k]`` is skip layer k's input share.
        With pose modulation, ``gain`` and ``shift`` (depth, width) are the frame's: layer k's shift
        joins its bias and layer k-1's gain scales layer k's weight columns (``h`` comes without
        layer 0's gain), so no per-point operation is added."""
        for k in range(1, len(self.mlp.hidden)):
            layer = self.mlp.hidden[k]
            if gain is None and k not in self.mlp.skips:
                h = layer(h)
            else:  # h's share of the layer (a skip layer's input share comes folded)
                w_h = layer.weight[:, :self.mlp.hidden[k - 1].out_features]
                h = F.linear(h, w_h, layer.bias) if gain is None else \
                    F.linear(h, w_h * gain[k - 1], layer.bias + shift[k])
                if k in self.mlp.skips:
                    h = h + x_folded[k]
            h = self.act(h)
        if gain is not None:
            return F.linear(h, self.mlp.out.weight * gain[-1], self.mlp.out.bias)
        return self.mlp.out(h)


class RuntimeGraph(nn.Module):
    """One frame of a :class:`NeuralGIF` as (points, per-frame constants) -> sdf or normals,
    with the same inputs as ``FieldGraph`` and the same values (see the module docstring)."""

    def __init__(self, model: NeuralGIF, output: str, normalize: bool = True, features: bool = False) -> None:
        """``output``: ``sdf``, ``normal`` (f_norm's posed unit normal at posed points) or ``normal_head``
        (the same normal from a point's blend weights and offset instead of f_w and f_def: the
        runtime interpolates those along a mesh vertex's grid edge from the SDF pass).
        ``features``: the SDF path also returns each point's blend weights (P, 24) and its offset
        p_c - p_bar (P, 3), what ``normal_head`` takes. ``normalize=False``: the normal paths return
        the posed vector before its normalisation (what the export check needs to leave out points
        where the direction is ill-conditioned)."""
        super().__init__()
        self.normalize, self.features = normalize, features
        if output not in ("sdf", "normal", "normal_head"):
            raise ValueError(f"output: expected 'sdf', 'normal' or 'normal_head', got {output!r}")
        if features and output != "sdf":
            raise ValueError("features: only the sdf path gives them")
        self.model, self.output, self.cfg = model, output, model.cfg
        cfg = model.cfg
        self.input_names = ["points", "transforms", "joints", "rest_joints", "pose"]
        if cfg.num_betas:
            self.input_names.append("betas")
        if model.f_w is None or output == "normal_head":
            self.input_names.append("point_weights")
        if output == "normal_head":
            self.input_names.append("offsets")
        elif model.takes_prior:  # f_w refines the nearest body vertex's weights
            self.input_names.append("body_weights")
        s = cfg.coordinate_scale
        self.register_buffer("S_w", _sincos_matrix(cfg.weights_freqs, s), persistent=False)
        self.register_buffer("S_def", _sincos_matrix(cfg.deform_freqs, s), persistent=False)
        self.register_buffer("S_sdf", _sincos_matrix(cfg.sdf_freqs, s), persistent=False)
        self.register_buffer("S_norm", _sincos_matrix(cfg.normal_freqs, s), persistent=False)
        self.register_buffer("S_shape", _sincos_matrix(cfg.shape_freqs, s), persistent=False)
        self.parent = _PARENT
        r = model.bone_radii
        self.register_buffer("bone_radius", torch.maximum(r, r[_PARENT]), persistent=False)

    # -- the pieces ------------------------------------------------------------------------------
    @staticmethod
    def _pe(u: Tensor, S: Tensor, freqs: int) -> list[Tensor]:
        """The sin/cos part of the positional encoding of ``u`` (P, 3) (its linear part is folded)."""
        if freqs == 0:
            return []
        xs = u @ S
        return [torch.sin(xs), torch.cos(xs)]

    def _weights(self, q: Tensor, c: Tensor, R: Tensor, t: Tensor, rest: Tensor, dist: Tensor,
                 betas: Tensor | None = None, prior: Tensor | None = None) -> Tensor:
        """f_w's blend weights (P, 24) for points ``q`` = p - c."""
        cfg, mlp = self.cfg, self.model.f_w
        W, b = mlp.hidden[0].weight, mlp.hidden[0].bias  # (width, in)
        n_pe = 3 + 6 * cfg.weights_freqs
        s = cfg.coordinate_scale
        # local = R0^T (p - t0) - r0 = q @ R0 + ((c - t0) @ R0 - r0)
        k0 = (c - t[0]) @ R[0] - rest[0]
        local = (q @ R[0] + k0) / s
        W_lin = W[:, :3] / s  # (width, 3)
        A = R[0] @ W_lin.T  # (3, width)
        bias = b + (k0 @ W_lin.T)
        cols = [q]
        mats = [A]
        sc = self._pe(local, self.S_w, cfg.weights_freqs)
        cols += sc
        mats += [W[:, 3:n_pe].T] if sc else []
        cols.append(dist)
        mats.append(W[:, n_pe:n_pe + NUM_JOINTS].T)
        off = n_pe + NUM_JOINTS
        if cfg.bone_coordinates:
            # bc_j = R_j^T (p - t_j) - r_j = q @ R_j + k_j
            Wbc = W[:, off:off + 3 * NUM_JOINTS].reshape(W.shape[0], NUM_JOINTS, 3)  # (width, 24, 3)
            off += 3 * NUM_JOINTS
            kj = torch.einsum("ja,jab->jb", c[None] - t, R) - rest  # (24, 3)
            A = A + torch.einsum("jab,ojb->ao", R, Wbc)
            mats[0] = A
            bias = bias + torch.einsum("jb,ojb->o", kj, Wbc)
        if cfg.num_betas:  # the same for every point: part of the bias
            bias = bias + betas @ W[:, off:off + cfg.num_betas].T
        x = torch.cat(cols, dim=-1)
        h = mlp.act(x @ torch.cat(mats, dim=0) + bias)
        logits = _Layers(mlp).rest(h, {})
        if prior is not None:
            logits = logits + torch.log(prior + cfg.prior_floor)
        return torch.softmax(logits, dim=-1)

    def _first(self, mlp: MLP, freqs: int, S: Tensor, p: Tensor, w: Tensor, dist: Tensor, rest: Tensor,
               theta: Tensor, betas: Tensor | None) -> Tensor:
        """An f_def/f_CSDF/f_norm network on canonical points ``p`` (P, 3) with the pose features."""
        cfg = self.cfg
        u = (p - rest[0]) / cfg.coordinate_scale
        sc = self._pe(u, S, freqs)
        x = torch.cat([u, *sc, w, dist], dim=-1)
        n_pe = 3 + 6 * freqs

        def fold(Wx: Tensor, bias: Tensor | None) -> tuple[Tensor, Tensor]:
            """Wx: (width, n_in) input weights -> (cols of x, width) matrix and the folded bias."""
            Wwt = Wx[:, n_pe:n_pe + 3 * NUM_JOINTS].reshape(Wx.shape[0], NUM_JOINTS, 3)
            M_theta = torch.einsum("jk,ojk->jo", theta, Wwt)  # (24, width)
            off = n_pe + 3 * NUM_JOINTS
            mat = torch.cat([Wx[:, :n_pe].T, M_theta, Wx[:, off:off + NUM_JOINTS].T], dim=0)
            b = torch.zeros(Wx.shape[0], dtype=Wx.dtype) if bias is None else bias
            off += NUM_JOINTS
            if cfg.full_pose:  # the same for every point: part of the bias
                k = theta_dim(cfg.theta_encoding)
                b = b + theta_features(theta, cfg.theta_encoding) @ Wx[:, off:off + k].T
                off += k
            if betas is not None:
                b = b + betas[:cfg.num_betas] @ Wx[:, off:].T
            return mat, b

        mat0, b0 = fold(mlp.hidden[0].weight, mlp.hidden[0].bias)
        gain = shift = None
        if mlp.film is not None:  # NeuralGIF.condition for one frame: theta (root as pose_root says), betas
            cond = theta.reshape(1, -1) if betas is None else torch.cat([theta.reshape(1, -1), betas[None, :cfg.num_betas]], -1)
            gain, shift = (m[0] for m in mlp.modulation(cond))
            b0 = b0 + shift[0]
        h = mlp.act(x @ mat0 + b0)
        skips = {}
        for k in mlp.skips:
            if 0 < k < len(mlp.hidden):
                Wk = mlp.hidden[k].weight
                mk, bk = fold(Wk[:, mlp.hidden[k - 1].weight.shape[0]:], None)
                skips[k] = x @ mk + bk
        return _Layers(mlp).rest(h, skips, gain, shift)

    def _shape(self, p_bar: Tensor, rest: Tensor, betas: Tensor) -> Tensor:
        """f_def-beta on canonical points: its betas columns folded into the first layer's bias."""
        cfg, mlp = self.cfg, self.model.f_shape
        u = (p_bar - rest[0]) / cfg.coordinate_scale
        x = torch.cat([u, *self._pe(u, self.S_shape, cfg.shape_freqs)], dim=-1)
        W, b = mlp.hidden[0].weight, mlp.hidden[0].bias
        n_pe = 3 + 6 * cfg.shape_freqs
        h = mlp.act(x @ W[:, :n_pe].T + b + betas[:cfg.num_betas] @ W[:, n_pe:n_pe + cfg.num_betas].T)
        skips = {}
        for k in mlp.skips:
            if 0 < k < len(mlp.hidden):
                Wk = mlp.hidden[k].weight[:, mlp.hidden[k - 1].out_features:]
                skips[k] = x @ Wk[:, :n_pe].T + betas[:cfg.num_betas] @ Wk[:, n_pe:].T
        return _Layers(mlp).rest(h, skips)

    def _bone_bound(self, q: Tensor, Jc: Tensor) -> Tensor:
        """(P,) the model's bone bound: min over bones of (distance to the bone - its radius)."""
        a = Jc[self.parent]  # (24, 3) start of each bone (the pelvis' bone is its joint)
        e = Jc - a  # (24, 3)
        ee = (e * e).sum(-1)
        qa = (q * q).sum(-1, keepdim=True) - 2.0 * q @ a.T + (a * a).sum(-1)  # |q - a|^2
        u = q @ e.T - (a * e).sum(-1)  # (q - a) . e
        tt = torch.clamp(u / (ee + 1e-12), 0.0, 1.0)
        d2 = qa - 2.0 * tt * u + tt * tt * ee
        d = torch.sqrt(torch.clamp(d2, min=0.0) + 1e-12)
        return (d - self.bone_radius).min(-1).values

    def forward(self, points, transforms, joints, rest_joints, pose, *extra):
        cfg, model = self.cfg, self.model
        named = dict(zip(self.input_names[5:], extra))
        betas = named.get("betas")
        R, t = transforms[:, :3, :3], transforms[:, :3, 3]
        c = joints[0]
        q = points - c
        Jc = joints - c
        dist_posed = _distances(q, Jc, cfg.distances)
        if "point_weights" in named:
            w = named["point_weights"]
        else:
            w = self._weights(q, c, R, t, rest_joints, dist_posed, betas, named.get("body_weights"))
        # p_bar = (sum_i w_i B_i)^-1 p (Eq. 2), as NeuralGIF.unpose
        T = (w @ transforms[:, :3, :].reshape(NUM_JOINTS, 12)).reshape(-1, 3, 4)
        inv = inverse_3x3(T[:, :, :3])
        p_bar = (inv @ (points - T[:, :, 3])[:, :, None])[:, :, 0]
        theta = pose.reshape(NUM_JOINTS, 3)
        if not cfg.pose_root:
            theta = torch.cat([torch.zeros_like(theta[:1]), theta[1:]], dim=0)
        if cfg.canonical_distances:
            r0 = rest_joints[0]
            dist = _distances(p_bar - r0, rest_joints - r0, cfg.distances)
        else:
            dist = dist_posed
        off = named.get("offsets")  # p_c - p_bar: f_def's offset plus f_def-beta's
        if self.output != "normal_head":
            if model.f_def is not None:
                off = cfg.deform_scale * self._first(model.f_def, cfg.deform_freqs, self.S_def, p_bar, w, dist,
                                                     rest_joints, theta, betas)
            if model.f_shape is not None:  # Eq. 6: the shape offset, from p_bar and the betas
                shape = cfg.shape_scale * self._shape(p_bar, rest_joints, betas)
                off = shape if off is None else off + shape
        p_c = p_bar if off is None else p_bar + off
        if self.output == "sdf":
            sdf = self._first(model.f_csdf, cfg.sdf_freqs, self.S_sdf, p_c, w, dist, rest_joints, theta, betas)[:, 0]
            sdf = torch.maximum(sdf, self._bone_bound(q, Jc))
            if not self.features:
                return sdf
            # no offset (ablation (b)): zeros of the points' length (zeros_like would trace to a fixed one)
            return sdf, w, (0.0 * p_bar if off is None else off)
        n_c = self._first(model.f_norm, cfg.normal_freqs, self.S_norm, p_c, w, dist, rest_joints, theta, betas)
        n = (T[:, :, :3] @ n_c[:, :, None])[:, :, 0]
        if not self.normalize:
            return n
        return n / torch.sqrt((n * n).sum(-1, keepdim=True) + 1e-12)
