"""Which synthetic sequences exist, what each one is, and the seed each one derives.

Names follow ViViD (so extraction's split lists apply unchanged; spelling ``aggresive`` is
ViViD's own) plus validation-only ``<scene>_val<k>`` sequences::

    indoor_<motion>_<condition>   motion ∈ robust | unstable | aggresive,
                                  condition ∈ global | local | dark | varying
    outdoor_robust_<day|night><k> vehicle, day or night
    indoor_val<k>, outdoor_val<k> validation-only, flavours cycle through :data:`_INDOOR_VAL`
                                  and :data:`_OUTDOOR_VAL`

Motion: ``robust`` slow handheld, ``unstable`` shaky handheld, ``aggresive`` fast with large
rotations; ``global`` walks through the scene, ``local`` moves within a small area. Thermal is
illumination-invariant, so ``dark``/``varying``/``day``/``night`` change what is *hot* (lamps on
or off, sun-heated road, cold night sky) and the ambient temperature, not the light.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass

from thermodepth.vivid import TEST, TRAIN

MOTIONS: tuple[str, ...] = ("robust", "unstable", "aggresive")
INDOOR_CONDITIONS: tuple[str, ...] = ("global", "local", "dark", "varying")
OUTDOOR_CONDITIONS: tuple[str, ...] = ("day", "night")

# Flavours of the validation-only sequences, cycled by index: a spread of motions and conditions
# so that checkpoint selection sees lit, dark, slow and fast sequences (never a test sequence).
_INDOOR_VAL: tuple[tuple[str, str], ...] = (
    ("robust", "global"),
    ("aggresive", "dark"),
    ("unstable", "varying"),
    ("robust", "local"),
)
_OUTDOOR_VAL: tuple[str, ...] = ("night", "day")

_INDOOR_RE = re.compile(rf"^indoor_({'|'.join(MOTIONS)})_({'|'.join(INDOOR_CONDITIONS)})$")
_OUTDOOR_RE = re.compile(r"^outdoor_robust_(day|night)(\d+)$")
_VAL_RE = re.compile(r"^(indoor|outdoor)_val([1-9]\d*)$")


@dataclass(frozen=True)
class SequenceSpec:
    """What a sequence name means.

    Attributes:
        name: the sequence name.
        scene: ``"indoor"`` or ``"outdoor"``.
        motion: ``robust`` | ``unstable`` | ``aggresive`` (outdoor: always ``robust``, a vehicle).
        condition: indoor ``global`` | ``local`` | ``dark`` | ``varying``;
            outdoor ``day`` | ``night``.
        local: whether the camera stays within a small area (indoor ``local``) instead of
            walking through the scene.
    """

    name: str
    scene: str
    motion: str
    condition: str
    local: bool


def parse_sequence(name: str) -> SequenceSpec:
    """Interpret a sequence name; an unknown name is a ``ValueError`` listing the accepted forms."""
    if m := _INDOOR_RE.match(name):
        motion, cond = m.groups()
        # dark/varying are ViViD's illumination variants of walking sequences.
        return SequenceSpec(name, "indoor", motion, cond, local=cond == "local")
    if m := _OUTDOOR_RE.match(name):
        return SequenceSpec(name, "outdoor", "robust", m.group(1), local=False)
    if m := _VAL_RE.match(name):
        scene, k = m.group(1), int(m.group(2))
        if scene == "indoor":
            motion, cond = _INDOOR_VAL[(k - 1) % len(_INDOOR_VAL)]
            return SequenceSpec(name, "indoor", motion, cond, local=cond == "local")
        return SequenceSpec(name, "outdoor", "robust", _OUTDOOR_VAL[(k - 1) % 2], local=False)
    raise ValueError(
        f"unknown synthetic sequence {name!r}: expected indoor_<{'|'.join(MOTIONS)}>_"
        f"<{'|'.join(INDOOR_CONDITIONS)}>, outdoor_robust_<day|night><k>, indoor_val<k> "
        "or outdoor_val<k>"
    )


def default_sequence_names(num_val_sequences: int) -> list[str]:
    """Every sequence of the default dataset: ViViD's train and test names, then the val ones."""
    if num_val_sequences < 0:
        raise ValueError(f"num_val_sequences must be >= 0, got {num_val_sequences}")
    names: list[str] = []
    for scene in ("indoor", "outdoor"):
        names += [*TRAIN[scene], *TEST[scene]]
        names += [f"{scene}_val{k}" for k in range(1, num_val_sequences + 1)]
    return names


def sequence_seed(seed: int, name: str) -> int:
    """A 64-bit seed from the master seed and the name (sha256: stable across runs and
    processes, unlike Python's salted ``hash``), so each sequence is reproducible on its own."""
    digest = hashlib.sha256(f"thermodepth-synth/{seed}/{name}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def space_seed(seed: int, scene: str) -> int:
    """A 64-bit seed of the scene type's shared space (``synth.layout: shared_space``) from the
    master seed alone: every sequence of the dataset moves through the same space."""
    digest = hashlib.sha256(f"thermodepth-synth-space/{seed}/{scene}".encode()).digest()
    return int.from_bytes(digest[:8], "little")
