"""The named synthetic subjects: body shape and garments, as frozen dataclasses.

Every garment is a deterministic function of pose (and, for ``dynamic`` subjects, of the last
few poses). ``SUBJECTS`` is the registry ``ngif synth --subject NAME`` picks from; ``default``
is the subject the default profile is trained on.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class Skirt:
    """A skirt or dress: spans the gap between the legs, so its surface there depends on both."""

    waist_above_hips: float = 0.10
    """Waistband height above the hip joints, metres."""
    hem: float = 0.85
    """Hem position along the thigh: 0 at the hips, 1 at the knees (above 1: a longer dress)."""
    ease: float = 0.025
    """Gap between leg surface and skirt at the waist, metres."""
    flare: float = 0.22
    """Extra radius per metre below the waist."""
    fold_depth: float = 0.008
    """Depth of the vertical folds, metres; their phase follows the hip angles."""
    folds: int = 9
    """Number of folds around the skirt."""


@dataclass(frozen=True)
class Top:
    """A jacket, shrug or shirt: a layer over the torso and arms."""

    hem_above_hips: float = 0.02
    """Hem height above the hip joints, metres."""
    sleeve: float = 0.75
    """Sleeve end as a fraction of the arm from shoulder (0) to wrist (1)."""
    open_front: float = 0.07
    """Half-width of the open front at the hem, metres (0: closed); it narrows to the neck."""
    ease: float = 0.012
    """Layer thickness with the arms down, metres."""
    ease_arm_raise: float = 0.03
    """Extra thickness on the sides and back as the arms rise to horizontal, metres."""
    drape: float = 0.08
    """How far the front panels hang off the chest, per metre below the chest."""


@dataclass(frozen=True)
class Pants:
    """Trousers or shorts."""

    waist_above_hips: float = 0.09
    length: float = 0.95
    """Leg length as a fraction from hips (0) to ankles (1); about 0.45 for shorts."""
    ease: float = 0.010


@dataclass(frozen=True)
class Wrinkles:
    """Folds at elbows and knees whose depth grows with the joint's flexion."""

    elbows: float = 0.006
    """Depth at full flexion, metres (0 turns them off)."""
    knees: float = 0.0
    wavelength: float = 0.035
    """Spacing of the folds along the limb, metres."""


@dataclass(frozen=True)
class SoftTissue:
    """Pose-driven bulging, and (dynamic) jiggle from the pelvis' vertical acceleration."""

    belly: float = 0.012
    """Outward bulge of the belly at full forward spine flexion, metres."""
    biceps: float = 0.008
    """Biceps bulge at full elbow flexion, metres."""
    jiggle: float = 0.0
    """Metres of bulge per m/s^2 of pelvis vertical acceleration (0: static subject)."""


@dataclass(frozen=True)
class Subject:
    name: str
    description: str
    betas: tuple[float, ...] = ()
    """Shape of the default body (its first betas); empty = the mean shape."""
    skirt: Skirt | None = None
    top: Top | None = None
    pants: Pants | None = None
    wrinkles: Wrinkles = field(default_factory=Wrinkles)
    soft: SoftTissue = field(default_factory=SoftTissue)

    @property
    def dynamic(self) -> bool:
        return self.soft.jiggle > 0

    def to_dict(self) -> dict:
        return asdict(self)


SUBJECTS: dict[str, Subject] = {s.name: s for s in [
    Subject("default", "knee-length skirt, open 3/4-sleeve jacket, elbow folds, soft tissue",
            skirt=Skirt(), top=Top(), wrinkles=Wrinkles(elbows=0.006)),
    Subject("dress", "long flared dress, short sleeves; taller, slimmer body",
            betas=(1.2, -0.8), skirt=Skirt(hem=1.35, flare=0.3, ease=0.03), top=Top(sleeve=0.3, open_front=0.0, ease=0.006,
                                                                                    ease_arm_raise=0.01, drape=0.0),
            wrinkles=Wrinkles(elbows=0.0)),
    Subject("trousers", "long trousers with knee folds, closed long-sleeve shirt; heavier body",
            betas=(-0.6, 1.2, 0.5), pants=Pants(), top=Top(sleeve=0.95, open_front=0.0, ease=0.008, ease_arm_raise=0.015,
                                                        drape=0.0, hem_above_hips=-0.05),
            wrinkles=Wrinkles(elbows=0.005, knees=0.008)),
    Subject("shorts-dynamic", "shorts and a loose open shrug; soft tissue jiggles with the motion (dynamic)",
            betas=(0.4, 0.6, -0.8), pants=Pants(length=0.45, ease=0.012),
            top=Top(sleeve=0.35, hem_above_hips=0.25, open_front=0.12, ease=0.015, ease_arm_raise=0.04),
            soft=SoftTissue(belly=0.015, biceps=0.01, jiggle=0.002)),
]}
"""Named subjects; ``default`` is what the default profile is trained on."""


def get_subject(name: str) -> Subject:
    try:
        return SUBJECTS[name]
    except KeyError:
        raise KeyError(f"no subject {name!r}; known: {', '.join(SUBJECTS)}") from None
