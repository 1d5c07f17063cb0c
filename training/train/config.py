"""Training configuration: the staged schedule of Sec. 3.5, losses (Eq. 7-8), batches, validation.

Ready-made variants are the presets of :data:`PRESETS` (``--config NAME``): the paper's Table 2
ablations (nearest-body weights; no displacement) trained with the same budget, the residual f_w,
contact skinning and the multi-subject model.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from training.data.sampling import SamplingConfig
from training.model.config import ModelConfig


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms; 0 turns a term off."""

    sdf: float = 0.0
    """L_SDF = |d* - d| on surface and near-surface points (Eq. 7), metres."""
    weights_body: float = 0.0
    """L1 between f_w at posed body vertices and the body's own skinning weights (official code)."""
    weights_points: float = 0.0
    """L1 between f_w at query points and the weights of their nearest body vertex (official code)."""
    offset: float = 0.0
    """L_dp = ||dp||^2 (Eq. 8), m^2: keeps the displacement small so f_w explains articulation."""
    normal: float = 0.0
    """L_norm = 1 - n . n* (Eq. 7) on points with |d| < normal_band."""


@dataclass(frozen=True)
class StageConfig:
    """One stage: which networks train, with what losses, for how long."""

    name: str = "stage"
    steps: int = 1000
    train: tuple[str, ...] = ("sdf",)
    """Networks whose weights this stage updates: weights (f_w), deform (f_def), sdf (f_CSDF), normal (f_norm).
    The others are frozen."""
    displacement: bool = True
    """Apply f_def in this stage's forward pass (off in stage ii, before f_def trains)."""
    lr: float = 1e-3
    """Adam learning rate at the start of the stage."""
    lr_end: float = 1e-4
    """Learning rate at the end of the stage (cosine decay)."""
    loss: LossWeights = field(default_factory=LossWeights)
    normal_band: float = 0.01
    """delta of the normal loss: only points with |d| < delta (metres) supervise f_norm."""
    hold: tuple[str, ...] = ()
    """Networks of ``train`` held frozen for the stage's first ``hold_steps`` steps, while the
    others settle: in stage ii a freshly initialised f_CSDF sends large, noisy gradients through
    the un-posing into the pre-trained f_w, which on poses over the joints' whole ranges wrecked its
    weights within a dozen steps (docs/model.md, "Holding f_w while f_CSDF starts")."""
    hold_steps: int = 0
    """Steps at the stage's start during which ``hold`` stays frozen (0: none)."""
    hold_lr: float = 1.0
    """After ``hold_steps``, the ``hold`` networks train at this fraction of the stage's learning rate."""


def default_stages() -> tuple[StageConfig, ...]:
    """Sec. 3.5: (i) f_w on body points; (ii) f_w + f_CSDF; (iii) f_w frozen, f_CSDF + f_def; then f_norm.

    The step counts go with ``BatchConfig.frames`` = 8: twice the steps of half the batch that the
    schedule had until 2026-12-19 (16 scans, 1000 / 4000 / 17000 / 1500 steps), the same points
    seen for about 5 % more time, and better on every held-out figure (docs/model.md, "Half the batch,
    twice the steps")."""
    return (
        StageConfig("skinning", 2000, ("weights",), displacement=False, lr=2e-3, lr_end=2e-4,
                    loss=LossWeights(weights_body=1.0, weights_points=1.0)),
        StageConfig("sdf", 8000, ("weights", "sdf"), displacement=False, lr=1e-3, lr_end=3e-4,
                    loss=LossWeights(sdf=1.0, weights_body=0.02, weights_points=0.005)),
        StageConfig("deform", 34000, ("deform", "sdf"), displacement=True, lr=5e-4, lr_end=2e-5,
                    loss=LossWeights(sdf=1.0, offset=1.0)),
        StageConfig("normals", 3000, ("normal",), displacement=True, lr=1e-3, lr_end=5e-5,
                    loss=LossWeights(normal=1.0)),
    )


@dataclass(frozen=True)
class BatchConfig:
    """What one optimisation step sees."""

    frames: int = 8
    """Scans per batch (16 until 2026-12-19: half the batch for twice the steps learns more from the
    same points; see ``default_stages``)."""
    surface: int = 128
    """Surface points per scan (target distance 0)."""
    near: tuple[int, ...] = (256, 128)
    """Near-surface points per scan for each noise sigma of the sample cache."""
    uniform: int = 64
    """Points per scan uniform in the scan's padded box (far from the surface)."""
    surface_weight: float = 1.0
    """Weight of the surface points in the SDF loss (the loss is a weighted mean)."""
    near_weights: tuple[float, ...] = (1.0, 0.5)
    """Weight of each near-surface set in the SDF loss."""
    uniform_weight: float = 0.5
    """Weight of the uniform points in the SDF loss: they only need the right sign and a rough size."""
    body: int = 256
    """Posed body vertices per scan (skinning-weight supervision)."""
    focus: float = 0.5
    """Hard-example draws: this fraction of each scan's surface and near-surface points is drawn in
    proportion to the SDF error the model last made at each cached point (at least ``focus_floor``),
    the rest uniformly; only in stages with an SDF loss. 0: every draw uniform (the paper's). On the
    default subject's held-out poses 0.5 took Chamfer from 2.01 to 1.80 mm, IoU 0.961 to 0.965 and
    F-score 97.4 to 97.9 % for 3.5 % more training time (docs/model.md, "Hard-example draws"). The errors
    are kept per process and only a single process's run checkpoints and restores them; a run on
    several processes (or resumed from one) starts them afresh. A checkpoint resumes only with the
    focus it was trained with."""
    scan_focus: float = 0.0
    """Scan-level hard-example draws: this fraction of a batch's scans is drawn in proportion to the
    mean SDF error the model made at the scan's uniformly drawn surface and near-surface points the
    last time it was drawn (scaled as for ``focus``), the rest uniformly; only in stages with an SDF
    loss. 0 (the default): every scan equally often. Hard poses (a hand against the skirt) then get
    more of the budget than easy ones. On the default subject 0.5 came out level (docs/model.md, "Hard-example
    draws"): its scans' errors differ little (0.9-1.8 mm), so the draws change little. A checkpoint
    resumes only with the scan_focus it was trained with."""
    focus_floor: float = 0.001
    """Metres: the least error a point is drawn by in focused draws, so points already fitted are
    still drawn now and then."""
    focus_band: float = 0.01
    """Metres: a point's error counts in full within this of the surface, and scaled by
    focus_band / |distance| farther out (an error 10 cm off moves the surface less than one on it)."""
    focus_init: float = 0.01
    """Metres: the error a cached point counts as before it is first drawn (above most errors, so
    focused draws visit every point early on)."""


@dataclass(frozen=True)
class ValidationConfig:
    """Held-out whole sequences, and how often their loss is measured."""

    sequences: tuple[str, ...] = ()
    """Sequence names held out (``folder/sequence`` when several datasets are given); empty: a seeded draw."""
    fraction: float = 0.1
    """Fraction of the sequences drawn when ``sequences`` is empty (at least one, if there are two or more)."""
    every: int = 500
    """Steps between validation passes."""
    points: int = 4096
    """Near-surface points per validation scan."""


POINT_WEIGHT_KINDS = ("nearest", "diffused")
"""What ``PointWeightsConfig.kind`` may be."""


@dataclass(frozen=True)
class PointWeightsConfig:
    """The blend weights f_w is taught at query points (the ``weights_points`` loss).

    ``nearest`` copies the weights of the nearest posed body vertex, as the official code does.
    Off the body that target jumps where the nearest vertex changes bone: halfway between the legs
    a skirt point is the left thigh's on one side and the right thigh's on the other, so the
    canonical skirt is torn there and f_CSDF has to learn the tear for every pose. ``diffused``
    spreads the body's weights outwards (a kernel over body vertices whose width grows with the
    point's distance to the body), so such a point blends both thighs and moves with both; on
    the body it is the nearest vertex's weights still."""
    kind: str = "nearest"
    """``nearest`` or ``diffused``. Measured on the default subject (docs/model.md, "Diffused skinning
    targets"): diffused fits the held-out random poses' skirt a little better and tears the hand that
    hangs beside the skirt in the walk (it blends hand and hip weights there), so nearest stays the
    default."""
    spread: float = 1.0
    """Kernel width as a fraction of the point's distance to the body (diffused)."""
    blend: float = 0.02
    """Metres: within this of the body the target fades to the nearest vertex's weights (diffused)."""
    neighbours: int = 48
    """Body vertices the kernel reaches (the nearest of every ``stride``-th vertex)."""
    stride: int = 8
    """Every stride-th body vertex carries the kernel (a coarser body reaches farther)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``ngif train`` does, with its defaults."""

    model: ModelConfig = field(default_factory=ModelConfig)
    stages: tuple[StageConfig, ...] = field(default_factory=default_stages)
    batch: BatchConfig = field(default_factory=BatchConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    """Training samples per scan (the sample cache)."""
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    point_weights: PointWeightsConfig = field(default_factory=PointWeightsConfig)
    """Targets of f_w at query points."""
    weights_loss: str = "kl"
    """How f_w's weights are compared with target weights: ``kl`` (KL divergence of the softmax from the
    target) or ``l1`` (the official code's). L1 through a softmax stops learning once the softmax
    saturates on a wrong joint; KL keeps a gradient there."""
    seed: int = 0
    """Seeds the network initialisation and the batch draws: one machine, same seed, same run."""
    precision: str = "auto"
    """fp32, bf16 (autocast of the matrix products) or auto (bf16 on CPUs with bf16 matrix instructions,
    AMX or AVX-512 BF16, fp32 elsewhere on CPU; bf16 on CUDA GPUs that support it)."""
    device: str = "auto"
    """cpu, cuda or auto (a CUDA GPU when present)."""
    threads: int = 0
    """CPU threads for torch (0: all cores)."""
    checkpoint_every: int = 500
    """Steps between checkpoints (and at every stage end)."""
    cache_workers: int = 2
    """Processes that build the sample cache."""

    @property
    def total_steps(self) -> int:
        return sum(s.steps for s in self.stages)


def ablation_nearest_weights(base: TrainConfig | None = None) -> TrainConfig:
    """Table 2, first row: a canonical SDF with blend weights copied from the nearest posed body vertex
    (no f_w, no f_def), given the same number of steps as ``base``."""
    from dataclasses import replace
    base = base or TrainConfig()
    model = replace(base.model, skinning="nearest_body", displacement=False)
    sdf_steps = sum(s.steps for s in base.stages if "normal" not in s.train)
    sdf_stage = next(s for s in base.stages if "sdf" in s.train)
    lr_end = min(s.lr_end for s in base.stages if "sdf" in s.train)
    stages = (replace(sdf_stage, name="sdf", steps=sdf_steps, train=("sdf",), displacement=False, lr_end=lr_end,
                      loss=LossWeights(sdf=1.0)),) + tuple(s for s in base.stages if "normal" in s.train)
    return replace(base, model=model, stages=stages)


def ablation_no_displacement(base: TrainConfig | None = None) -> TrainConfig:
    """Table 2, second row: the learned canonical mapping f_w, no displacement f_def; the f_def stage
    keeps training f_CSDF alone (f_w frozen), so the step budget equals ``base``'s."""
    from dataclasses import replace
    base = base or TrainConfig()
    stages = tuple(replace(s, train=tuple(n for n in s.train if n != "deform"), displacement=False,
                           loss=replace(s.loss, offset=0.0)) for s in base.stages)
    return replace(base, model=replace(base.model, displacement=False), stages=stages)


def residual_skinning(base: TrainConfig | None = None) -> TrainConfig:
    """The full model with f_w refining the nearest posed body vertex's weights
    (``model.skinning=residual``): stage ii twice as long (taken from stage iii, so the budget equals
    ``base``'s) and without the point-weight term, which would pull f_w back to the very weights it
    corrects. On the default subject's held-out poses (docs/model.md, "The paper's Table 2 ablations") it
    scored 1.29 mm and IoU 0.9731 against the default's 1.56 mm and 0.9691, for a slower runtime
    (each query also looks up its nearest body vertex)."""
    from dataclasses import replace
    base = base or TrainConfig()
    stages = list(base.stages)
    ii = next(i for i, s in enumerate(stages) if "weights" in s.train and "sdf" in s.train)
    iii = next(i for i, s in enumerate(stages) if "deform" in s.train)
    moved = min(stages[ii].steps, stages[iii].steps - 1)
    stages[ii] = replace(stages[ii], steps=stages[ii].steps + moved, loss=replace(stages[ii].loss, weights_points=0.0))
    stages[iii] = replace(stages[iii], steps=stages[iii].steps - moved)
    return replace(base, model=replace(base.model, skinning="residual"), stages=tuple(stages))


def residual_no_displacement(base: TrainConfig | None = None) -> TrainConfig:
    """Table 2, second row, for the bundled residual profile's recipe: ``residual-skinning`` (its f_w
    refining the nearest body vertex's weights) without f_def, the same step budget."""
    return ablation_no_displacement(residual_skinning(base))


def residual_contact(base: TrainConfig | None = None, radius: float = 0.10, margin: float = 0.05) -> TrainConfig:
    """``residual-skinning`` with a second skinning where an arm touches the rest of the body or the
    clothes (``model.contact_radius``, 10 cm): such a point keeps the smaller signed distance of the
    arm's skinning and that of its nearest vertex off the arms, so the model need not bend one
    canonical SDF around a hand held against the skirt. On the default subject's held-out poses
    (docs/model.md, "Contact skinning") 1.18 mm and IoU 0.9763 against the residual f_w's 1.28 mm and
    0.9736 on the same data, and with twice the random poses and the margin below (the bundled
    ``--profile contact``) 1.10 mm, IoU 0.9778, F-score 99.11 %; a step of the stages with the SDF
    term takes about a third longer, and a frame of the runtime a third to a half more than the
    default profile's (each point looks up its nearest body vertex, and the points in contact run
    the graphs twice; docs/model.md, "Contact skinning"). ``margin``
    (``model.contact_margin``, 5 cm since 2026-12-24) also puts in contact a point nearest an arm
    whose vertex off the arms is at most that much farther, however deep: with the radius alone the
    field had seams inside the chest where the radius ran out, and the sparse mesh missed 0.36 % of
    the dense one's area at 256 cells; trained with it 0.0065 %, the held-out figures level (docs/model.md,
    "The contact seams inside the chest")."""
    from dataclasses import replace
    cfg = residual_skinning(base)
    return replace(cfg, model=replace(cfg.model, contact_radius=radius, contact_margin=margin))


def multi_subject(base: TrainConfig | None = None, num_betas: int = 10) -> TrainConfig:
    """Sec. 3.4: one model for several body shapes. Betas join every sub-network's input and f_def-beta
    trains wherever f_CSDF trains with the whole field (the end-to-end stages), with the same budget."""
    from dataclasses import replace
    base = base or TrainConfig()
    stages = tuple(replace(s, train=(*s.train, "shape")) if "sdf" in s.train and "normal" not in s.train else s
                   for s in base.stages)
    return replace(base, model=replace(base.model, num_betas=num_betas), stages=stages)


def quick(base: TrainConfig | None = None) -> TrainConfig:
    """A few minutes on two cores, to try the whole pipeline (``ngif synth`` -> ``ngif train`` ->
    ``ngif eval`` / ``ngif preview``) on a small dataset: a tenth of ``base``'s steps in every stage
    and a quarter of its samples per scan, the same networks (so the profile runs at the runtime's
    usual speed). Its surface is rough (about a centimetre off on held-out poses, where the default
    recipe is a millimetre off): not for use."""
    from dataclasses import replace
    base = base or TrainConfig()
    stages = tuple(replace(s, steps=max(100, s.steps // 10), hold_steps=s.hold_steps // 10) for s in base.stages)
    sampling = replace(base.sampling, surface=base.sampling.surface // 4, per_sigma=base.sampling.per_sigma // 4,
                       uniform=base.sampling.uniform // 4)
    return replace(base, stages=stages, sampling=sampling)


PRESETS = {"default": TrainConfig, "quick": quick, "ablation-nearest-weights": ablation_nearest_weights,
           "ablation-no-displacement": ablation_no_displacement, "residual-skinning": residual_skinning,
           "residual-no-displacement": residual_no_displacement, "residual-contact": residual_contact,
           "multi-subject": multi_subject}
"""Named configurations ``--config NAME`` takes: the default (the paper's f_w), ``quick`` (a few
minutes, to try the pipeline), the paper's Table 2
ablations and the residual f_w derived from it (so their step budgets follow the default's); the
bundled residual profile is ``residual-skinning``, its ablation (b) ``residual-no-displacement``
(its (a) is ``ablation-nearest-weights``, which has no f_w to differ in)."""
