"""Training samples in memory: every cached scan's points as tensors, per-scan pose constants, batches.

``SampleBank.load`` reads the sample cache (``training.data.cache``) of a list of scans; the
split into training and validation scans is by whole sequence (``split_sequences``). Batches
are drawn with a seeded ``torch.Generator``, so a run (and a resumed run) is repeatable.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from runtime.body import BodyModel, pose_body
from runtime.fileio import read_npz
from training.model.networks import Frames
from training.train.config import POINT_WEIGHT_KINDS, BatchConfig, PointWeightsConfig


FOCUS_MAX = 60000.0
"""The largest error (metres) the hard-example draws' float16 tables hold."""


class SampleError(ValueError):
    """The cached samples do not fit the batch settings; the message says which."""


def frames_from_params(body: BodyModel, poses: np.ndarray, betas: np.ndarray | None,
                       trans: np.ndarray) -> Frames:
    """Per-frame constants of (S, 72) poses posed by ``runtime.body`` (the runtime's own kinematics)."""
    pb = pose_body(body, poses, betas, trans, with_vertices=False)
    f = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    bt = None if betas is None else f(betas)
    return Frames(transforms=f(pb.transforms), joints=f(pb.joints), rest_joints=f(pb.rest_joints),
                  pose=f(np.asarray(poses).reshape(-1, 24, 3)), betas=bt)


@dataclass
class Batch:
    """One optimisation step's points, F scans at a time."""

    frames: Frames
    points: Tensor
    """(F, P, 3) posed query points: surface points first, then each sigma's near points."""
    sdf: Tensor
    """(F, P) target signed distance (0 on the surface)."""
    normals: Tensor
    """(F, P, 3) normal of the closest scan surface point."""
    nearest_weights: Tensor
    """(F, P, 24) skinning weights of the nearest posed body vertex."""
    body_points: Tensor
    """(F, Pb, 3) posed body vertices."""
    body_weights: Tensor
    """(F, Pb, 24) their skinning weights."""
    sdf_weight: Tensor | None = None
    """(F, P) weight of each point in the SDF loss (by the set it was drawn from); None: all 1."""
    target_weights: Tensor | None = None
    """(F, P, 24) what f_w is taught at the points (``PointWeightsConfig``); None: ``nearest_weights``."""
    contact_weights: Tensor | None = None
    """(F, P, 24) the second skinning of points in contact (the weights of their second body vertex),
    where ``contact`` is set; None: no contact skinning."""
    contact: Tensor | None = None
    """(F, P) bool: the point has a second skinning, and its SDF is the smaller of the two."""
    scan_index: Tensor | None = None
    """(F,) int64 the bank's scans these are (for ``SampleBank.record_errors``)."""
    point_index: Tensor | None = None
    """(F, P) int64 each point's index within its set of the bank (the sets in ``drawn``'s order)."""
    drawn: tuple[tuple[str, int], ...] = ()
    """(set name, points per scan) of the point columns, in order."""
    focused: tuple[int, ...] = ()
    """Per entry of ``drawn``: how many of its first columns were hard examples (the rest uniform)."""

    @property
    def point_targets(self) -> Tensor:
        return self.nearest_weights if self.target_weights is None else self.target_weights

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0] * (self.points.shape[1] + self.body_points.shape[1]))


@dataclass
class PointSet:
    """One kind of sample of S scans (surface, near{k}, uniform), as tensors."""

    points: Tensor
    """(S, P, 3) posed points."""
    sdf: Tensor
    """(S, P) signed distance to the scan (0 for surface points)."""
    normals: Tensor
    """(S, P, 3) normal of the closest scan surface point."""
    body_index: Tensor
    """(S, P) int64 nearest posed body vertex."""
    target_weights: Tensor | None = None
    """(S, P, 24) float16 blend weights f_w is taught at each point; None: the nearest vertex's."""
    contact_index: Tensor | None = None
    """(S, P) int64 the second body vertex of points in contact (``model.contact_radius``), -1 for
    the rest; None: no point has a second skinning."""

    def index(self, i: Tensor) -> "PointSet":
        t = None if self.target_weights is None else self.target_weights[i]
        c = None if self.contact_index is None else self.contact_index[i]
        return PointSet(self.points[i], self.sdf[i], self.normals[i], self.body_index[i], t, c)


def diffused_weights(points: np.ndarray, body_vertices: np.ndarray, nearest: np.ndarray,
                     body_weights: np.ndarray, cfg: PointWeightsConfig) -> np.ndarray:
    """(P, 24) blend weights spread off the body (``PointWeightsConfig``) at (P, 3) posed points.

    A kernel over the ``neighbours`` nearest of every ``stride``-th posed body vertex, of width
    ``spread`` times the point's distance to the body (at least ``spread * blend``), relative to
    the nearest of them, so two bones the point is about equally far from share it; within
    ``blend`` of the body it fades to the weights of the nearest vertex (``nearest``, of the whole
    body). Every row sums to 1."""
    from scipy.spatial import cKDTree
    points = np.asarray(points, np.float64)
    coarse = np.arange(0, len(body_vertices), max(1, cfg.stride))
    k = min(cfg.neighbours, len(coarse))
    d, j = cKDTree(body_vertices[coarse]).query(points, k=k, workers=-1)
    d, j = d.reshape(len(points), k), j.reshape(len(points), k)
    dmin = np.linalg.norm(points - body_vertices[nearest], axis=1)
    sigma = cfg.spread * np.maximum(dmin, cfg.blend)
    kern = np.exp(-(d ** 2 - d[:, :1] ** 2) / (2 * sigma[:, None] ** 2))
    kern /= kern.sum(1, keepdims=True)
    from scipy.sparse import csr_matrix
    spread_to = csr_matrix((kern.ravel(), j.ravel(), np.arange(0, kern.size + 1, k)), shape=(len(points), len(coarse)))
    far = spread_to @ body_weights[coarse]
    lam = np.clip(dmin / max(cfg.blend, 1e-9), 0.0, 1.0)[:, None]
    w = (1 - lam) * body_weights[nearest] + lam * far
    return w / w.sum(1, keepdims=True)


@dataclass
class SampleBank:
    """Cached samples of S scans as tensors; see ``training.data.sampling`` for what each array is."""

    ids: list[str]
    """Scan identities, ``sequence:frame``."""
    sequences: list[str]
    """Sequence of each scan."""
    sets: dict[str, PointSet]
    """``surface``, ``near0``.. (one per sigma), ``uniform`` when the cache has it; in this order."""
    body_vertices: Tensor
    """(S, Vb, 3) the posed body of each scan."""
    body_weights: Tensor
    """(Vb, 24) the body's skinning weights."""
    frames: Frames
    sigmas: tuple[float, ...]
    poses: np.ndarray
    """(S, 72) float64, as in the scans' parameters (for identities and evaluation)."""
    errors: dict[str, Tensor] | None = None
    """Hard-example draws (``BatchConfig.focus``): (S, P) float16 |SDF error| the model last made at
    each point of the surface and near-surface sets, metres, scaled as :meth:`record_errors` says
    (``focus_init`` until a point is first drawn); None: draws are uniform. The trainer that draws
    focused batches from the bank owns it (a new trainer starts it afresh)."""

    scan_errors: Tensor | None = None
    """Scan-level hard-example draws (``BatchConfig.scan_focus``): (S,) float32 mean |SDF error|
    (scaled as the point errors are) at the surface and near-surface points drawn uniformly the last
    time each scan was drawn (``focus_init`` until then); None: scans are drawn uniformly."""

    FOCUS_SETS = ("surface", "near")
    """Sets (by name prefix) that hard-example draws reach; the uniform points stay uniform."""

    def start_focus(self, init: float, points: bool = True, scans: bool = False) -> None:
        """Keep an error per cached point (``points``) and per scan (``scans``), each starting at
        ``init`` metres, for hard-example draws."""
        self.errors = {n: torch.full(ps.sdf.shape, init, dtype=torch.float16)
                       for n, ps in self.sets.items() if n.startswith(self.FOCUS_SETS)} if points else None
        self.scan_errors = torch.full((self.num_scans,), init, dtype=torch.float32) if scans else None

    def record_errors(self, batch: Batch, err: Tensor, band: float = 0.01) -> None:
        """Store a batch's (F, P) per-point |SDF error| as its points' latest (the sets with a table),
        scaled by band / |target distance| where that is below 1: an error 10 cm from the surface
        moves the surface less than one on it; and each scan's mean over its uniformly drawn surface
        and near points as the scan's (with a scan table)."""
        if (self.errors is None and self.scan_errors is None) or batch.point_index is None:
            return
        scans, k, err = batch.scan_index.cpu()[:, None], batch.point_index.cpu(), err.detach().float().cpu()
        err = err * (band / batch.sdf.cpu().abs().clamp_min(band))
        lo, plain = 0, []
        focused = batch.focused or (0,) * len(batch.drawn)
        for (name, n), nf in zip(batch.drawn, focused):
            e = err[:, lo:lo + n]
            if name.startswith(self.FOCUS_SETS):
                plain.append((e[:, nf:], e))
            if self.errors is not None and name in self.errors:
                table, cols = self.errors[name], k[:, lo:lo + n]
                # a point whose error is not a number keeps its last one; the rest within float16's range
                e = torch.where(torch.isnan(e), table[scans, cols].float(), e).clamp(0.0, FOCUS_MAX)
                table[scans, cols] = e.half()
            lo += n
        if self.scan_errors is not None and plain:
            uniform = torch.cat([u for u, _ in plain], 1)
            # an unbiased estimate: the uniformly drawn points only (all of them with batch.focus=1)
            mean = (uniform if uniform.shape[1] else torch.cat([a for _, a in plain], 1)).nanmean(1)
            s = scans[:, 0]
            self.scan_errors[s] = torch.where(torch.isnan(mean), self.scan_errors[s], mean.clamp(0.0, FOCUS_MAX))

    @property
    def num_scans(self) -> int:
        return len(self.ids)

    @property
    def surface_points(self) -> Tensor:
        return self.sets["surface"].points

    @staticmethod
    def load(files: list[Path], sequences: list[str], body: BodyModel) -> "SampleBank":
        """Read cache files (one per scan) into one bank; ``sequences`` names each scan's sequence."""
        if not files:
            raise SampleError("no scans to train on")
        arrays: dict[str, list[np.ndarray]] = {}
        sigmas, names = None, None
        for path in files:
            try:
                z = read_npz(path, SampleError)
                if "sigmas" not in z:
                    raise SampleError(f"{path}: not a sample-cache file (no sigmas)")
                s = tuple(float(x) for x in z["sigmas"])
                here = ["surface"] + [f"near{k}" for k in range(len(s))] + (["uniform"] if "uniform_points" in z else [])
                if sigmas is None:
                    sigmas, names = s, here
                elif s != sigmas or here != names:
                    raise SampleError(f"{path}: sample sets {here} (sigmas {s}) differ from the other scans' "
                                      f"{names} ({sigmas}); rebuild the cache with one setting")
                keys = ["body_vertices", "pose", "betas", "trans", "surface_points", "surface_normals",
                        "surface_body_index"] + [f"{n}_{a}" for n in here[1:] for a in ("points", "sdf", "normals", "body_index")]
                got = {}
                for k in keys:
                    if k not in z:
                        raise SampleError(f"{path}: {k}: missing (rebuild the sample cache)")
                    got[k] = z[k]
            except SampleError as e:
                e.path = Path(path)  # the damaged file, for a caller that can sample it again
                raise
            for k, a in got.items():  # a file read whole or not at all
                arrays.setdefault(k, []).append(a)
        n_betas = max(len(b) for b in arrays["betas"])
        betas = np.stack([np.pad(b, (0, n_betas - len(b))) for b in arrays["betas"]]) if n_betas else None
        poses = np.stack(arrays["pose"])
        frames = frames_from_params(body, poses, betas, np.stack(arrays["trans"]))
        t = lambda k, dt=torch.float32: torch.as_tensor(np.stack(arrays[k]), dtype=dt)  # noqa: E731
        sets = {}
        for n in names:
            pts = t(f"{n}_points")
            sdf = torch.zeros(pts.shape[:2]) if n == "surface" else t(f"{n}_sdf")
            sets[n] = PointSet(pts, sdf, t(f"{n}_normals"), t(f"{n}_body_index", torch.int64))
        return SampleBank(ids=[f"{q}:{i}" for i, q in enumerate(sequences)], sequences=list(sequences), sets=sets,
                          body_vertices=t("body_vertices"), body_weights=torch.as_tensor(body.weights, dtype=torch.float32),
                          frames=frames, sigmas=sigmas, poses=poses)

    def with_point_weights(self, cfg: PointWeightsConfig, progress: bool = False) -> "SampleBank":
        """This bank with each set's f_w targets made by ``cfg`` (nothing to make for ``nearest``)."""
        if cfg.kind not in POINT_WEIGHT_KINDS:
            raise SampleError(f"point_weights.kind: expected one of {', '.join(POINT_WEIGHT_KINDS)}, got {cfg.kind!r}")
        if cfg.kind == "nearest":
            return self
        W = self.body_weights.numpy().astype(np.float64)
        # every set of a scan at once: one tree over its posed body
        out = self._per_scan(lambda s, pts, idx: diffused_weights(pts, self.body_vertices[s].numpy().astype(np.float64),
                                                                 idx, W, cfg).astype(np.float16),
                             "f_w targets", progress)
        return replace(self, sets={n: replace(ps, target_weights=out[n]) for n, ps in self.sets.items()})

    def with_contact(self, radius: float, progress: bool = False, margin: float = 0.0) -> "SampleBank":
        """This bank with each point's second skinning (``model.contact_radius``): for a point whose
        nearest body vertex is on an arm, the nearest vertex off the arms within ``radius`` metres
        (or ``margin`` farther than the nearest vertex, ``model.contact_margin``;
        ``runtime.skin.contact_alternatives``, what the runtime does each frame), -1 for the rest."""
        if not radius > 0:
            return self
        from runtime.skin import NearestVertex, contact_alternatives, contact_vertices
        try:
            arm, others = contact_vertices(self.body_weights.numpy())
        except ValueError as e:
            raise SampleError(f"model.contact_radius: body weights: {e}") from None

        def second(s: int, pts: np.ndarray, idx: np.ndarray) -> np.ndarray:
            verts = self.body_vertices[s].numpy().astype(np.float64)
            tree = NearestVertex(verts[others], "scipy")
            rows, alt = contact_alternatives(pts.astype(np.float64), idx, arm, tree, others, radius, margin=margin,
                                             vertices=verts)
            full = np.full(len(pts), -1, dtype=np.int64)
            full[rows] = alt
            return full

        out = self._per_scan(second, "contact", progress)
        return replace(self, sets={n: replace(ps, contact_index=out[n]) for n, ps in self.sets.items()})

    def _per_scan(self, fn, desc: str, progress: bool) -> dict[str, Tensor]:
        """``fn(scan, points (N, 3), body_index (N,))`` -> (N, ...) array, on all of a scan's sets at
        once, for every scan: set name -> (S, P, ...) tensor."""
        from tqdm import tqdm
        names = list(self.sets)
        sizes = [self.sets[n].points.shape[1] for n in names]
        parts: dict[str, list[Tensor]] = {n: [] for n in names}
        for s in tqdm(range(self.num_scans), desc=desc, unit="scan", disable=not progress):
            pts = np.concatenate([self.sets[n].points[s].numpy() for n in names])
            idx = np.concatenate([self.sets[n].body_index[s].numpy() for n in names])
            for n, part in zip(names, np.split(fn(s, pts, idx), np.cumsum(sizes)[:-1])):
                parts[n].append(torch.from_numpy(np.ascontiguousarray(part)))
        return {n: torch.stack(parts[n]) for n in names}

    def subset(self, idx: list[int]) -> "SampleBank":
        i = torch.as_tensor(idx, dtype=torch.int64)
        return SampleBank(ids=[self.ids[k] for k in idx], sequences=[self.sequences[k] for k in idx],
                          sets={n: ps.index(i) for n, ps in self.sets.items()}, body_vertices=self.body_vertices[i],
                          body_weights=self.body_weights, frames=self.frames.index(i), sigmas=self.sigmas,
                          poses=self.poses[idx])

    def counts(self, cfg: BatchConfig) -> dict[str, int]:
        """Points per scan of each set that ``cfg`` asks for; errors if the cache lacks a set."""
        want = {"surface": cfg.surface, **{f"near{k}": n for k, n in enumerate(cfg.near)}, "uniform": cfg.uniform}
        if len(cfg.near) != len(self.sigmas):
            raise SampleError(f"batch.near: {len(cfg.near)} counts, but the cache has {len(self.sigmas)} sigmas "
                              f"{self.sigmas}")
        if len(cfg.near_weights) != len(cfg.near):
            raise SampleError(f"batch.near_weights: {len(cfg.near_weights)} weights for {len(cfg.near)} near sets")
        if cfg.uniform and "uniform" not in self.sets:
            raise SampleError("batch.uniform: the sample cache has no uniform points (sampling.uniform = 0)")
        return {n: c for n, c in want.items() if c}

    def _gather(self, scans: Tensor, counts: dict[str, int], gen: torch.Generator | None, first: bool = False,
                focus: float = 0.0, floor: float = 0.0):
        pts, sdf, nrm, idx, tw, ks, nfs, ci = [], [], [], [], [], [], [], []
        for name, n in counts.items():
            ps = self.sets[name]
            avail = ps.points.shape[1]
            nf = int(round(focus * n)) if self.errors is not None and name in self.errors and not first else 0
            nfs.append(nf)
            if first:
                k = torch.arange(min(n, avail)).expand(len(scans), -1)
            elif nf:  # hard examples: in proportion to the last error seen at each point
                w = self.errors[name][scans].float().clamp_min(floor)
                k = torch.cat([torch.multinomial(w, nf, replacement=True, generator=gen),
                               torch.randint(avail, (len(scans), n - nf), generator=gen)], 1)
            else:
                k = torch.randint(avail, (len(scans), n), generator=gen)
            ks.append(k)
            s = scans[:, None]
            pts.append(ps.points[s, k])
            sdf.append(ps.sdf[s, k])
            nrm.append(ps.normals[s, k])
            idx.append(ps.body_index[s, k])
            tw.append(None if ps.target_weights is None else ps.target_weights[s, k])
            ci.append(None if ps.contact_index is None else ps.contact_index[s, k])
        targets = None if any(t is None for t in tw) else torch.cat(tw, 1).float()
        contact = None if any(c is None for c in ci) else torch.cat(ci, 1)
        return (torch.cat(pts, 1), torch.cat(sdf, 1), torch.cat(nrm, 1), torch.cat(idx, 1), targets, torch.cat(ks, 1),
                tuple(nfs), contact)

    def _contact_fields(self, c: Tensor | None) -> dict:
        """The Batch fields of the second skinning, from the gathered points' second body vertices ``c``."""
        if c is None:
            return {}
        has = c >= 0
        return {"contact": has, "contact_weights": self.body_weights[c.clamp_min(0)]}

    def _scans(self, cfg: BatchConfig, gen: torch.Generator, focus: bool) -> Tensor:
        """``cfg.frames`` scans, without repeats while there are enough; with ``focus`` and a scan
        table, ``cfg.scan_focus`` of them drawn in proportion to each scan's last error (at least
        ``focus_floor``), the rest uniformly from the others."""
        S = self.num_scans
        if cfg.frames > S:
            return torch.randint(S, (cfg.frames,), generator=gen)
        nf = int(round(cfg.scan_focus * cfg.frames)) if focus and self.scan_errors is not None else 0
        if not nf:
            return torch.randperm(S, generator=gen)[:cfg.frames]
        hard = torch.multinomial(self.scan_errors.clamp_min(cfg.focus_floor), nf, replacement=False, generator=gen)
        rest = torch.ones(S, dtype=torch.bool)
        rest[hard] = False
        others = torch.nonzero(rest)[:, 0]
        return torch.cat([hard, others[torch.randperm(len(others), generator=gen)[:cfg.frames - nf]]])

    def sample(self, cfg: BatchConfig, gen: torch.Generator, focus: bool = False) -> Batch:
        """A random batch: ``cfg.frames`` scans (without repeats while there are enough), their points;
        ``focus``: with ``cfg.focus`` of the surface and near points and ``cfg.scan_focus`` of the
        scans drawn as hard examples (:meth:`start_focus` first)."""
        scans = self._scans(cfg, gen, focus)
        counts = self.counts(cfg)
        pts, sdf, nrm, idx, targets, picked, nfs, contact = self._gather(
            scans, counts, gen, focus=cfg.focus if focus else 0.0, floor=cfg.focus_floor)
        vb = torch.randint(self.body_vertices.shape[1], (len(scans), cfg.body), generator=gen)
        per_set = {"surface": cfg.surface_weight, "uniform": cfg.uniform_weight,
                   **{f"near{k}": w for k, w in enumerate(cfg.near_weights)}}
        weight = None
        if any(per_set.get(n, 1.0) != 1.0 for n in counts):
            weight = torch.cat([torch.full((n,), float(per_set.get(name, 1.0))) for name, n in counts.items()])
            weight = weight.expand(len(scans), -1)
        return Batch(frames=self.frames.index(scans), points=pts, sdf=sdf, normals=nrm,
                     nearest_weights=self.body_weights[idx], body_points=self.body_vertices[scans[:, None], vb],
                     body_weights=self.body_weights[vb], sdf_weight=weight, target_weights=targets,
                     scan_index=scans, point_index=picked, drawn=tuple(counts.items()), focused=nfs,
                     **self._contact_fields(contact))

    def fixed(self, scans: list[int], counts: dict[str, int]) -> Batch:
        """A deterministic batch (the first points of each set): for validation."""
        s = torch.as_tensor(scans, dtype=torch.int64)
        pts, sdf, nrm, idx, targets, _, _, contact = self._gather(s, counts, None, first=True)
        empty = torch.zeros(len(scans), 0, 3)
        return Batch(frames=self.frames.index(s), points=pts, sdf=sdf, normals=nrm, nearest_weights=self.body_weights[idx],
                     body_points=empty, body_weights=torch.zeros(len(scans), 0, 24), target_weights=targets,
                     **self._contact_fields(contact))


def _keep_every_folder(names: list[str], val: list[str], rng: np.random.Generator) -> list[str]:
    """A seeded draw of validation sequences that held out every sequence of one ``--data`` folder
    (``folder/sequence`` names; a walk given as its own folder, a single sequence), with one of that
    folder's sequences given back to training and, in its place, one of another folder that keeps
    some for training; the draw as it was when no folder was emptied (so splits made before stay)."""
    def folder(n: str) -> str:
        return n.split("/", 1)[0] if "/" in n else ""
    groups: dict[str, list[str]] = {}
    for n in names:
        groups.setdefault(folder(n), []).append(n)
    if len(groups) < 2:
        return val
    val = list(val)
    for g in sorted(groups):
        if all(n in val for n in groups[g]):
            spare = [n for h, ns in sorted(groups.items()) if h != g and sum(x not in val for x in ns) >= 2
                     for n in ns if n not in val]
            if not spare:
                break
            val.remove(sorted(groups[g])[-1])
            val.append(str(rng.choice(spare)))
    return sorted(val)


def split_sequences(sequences: list[str], held_out: tuple[str, ...], fraction: float, seed: int,
                    folders: bool = False) -> tuple[list[str], list[str]]:
    """(training, validation) sequence names: whole sequences, ``held_out`` if given, else a seeded
    draw; with ``folders`` (names ``folder/sequence``, of several ``--data`` folders) one that leaves
    each folder some sequence to train on where it can (a folder of one sequence, drawn, went
    untrained: a new user's walk). One folder's own names may hold "/" (AMASS's ``CMU/01_01``): they
    are not folders, and the draw is as it was."""
    names = sorted(set(sequences))
    if held_out:
        unknown = sorted(set(held_out) - set(names))
        if unknown:
            raise SampleError(f"validation.sequences: unknown {unknown}; the data has {names}")
        val = sorted(held_out)
    elif len(names) >= 2 and fraction > 0:
        k = min(len(names) - 1, max(1, int(round(fraction * len(names)))))
        rng = np.random.default_rng(seed)
        val = sorted(rng.choice(names, size=k, replace=False).tolist())
        val = _keep_every_folder(names, val, rng) if folders else val
    else:
        val = []
    train = [n for n in names if n not in val]
    if not train:
        raise SampleError("every sequence is held out for validation; nothing is left to train on")
    return train, val
