"""The train/val/test protocols: which sequence goes in which split file.

The sequence names, the train/test partition and the test groups are ViViD's
(:mod:`thermodepth.vivid`). Upstream's validation lists are *test* sequences, so its best
checkpoint is chosen on test data; that is kept as the explicit ``paper`` protocol. The
``default`` protocol validates on sequences that are never tested on:

* the validation-only sequences ``<scene>_val1, <scene>_val2, ...`` where present (the synthetic
  source provides them);
* otherwise (the real ViViD has none) one training sequence per scene type is held out
  (:data:`thermodepth.vivid.DEFAULT_HOLDOUT`). If that sequence is absent, the last present
  training sequence of the scene is held out instead.

Table I of the paper reports indoor well-lit, indoor dark and outdoor night separately; those
groups are written as ``test_indoor_lit.txt``, ``test_indoor_dark.txt``, ``test_outdoor_night.txt``
(read with ``layout.read_split(root, "test", "indoor_lit")``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from thermodepth.vivid import (
    DEFAULT_HOLDOUT,
    PAPER_VAL,
    SCENES,
    TEST,
    TEST_GROUPS,
    TRAIN,
    VARYING_SEQ,
    WELL_LIT_SEQ,
)

PROTOCOLS: tuple[str, ...] = ("default", "paper")


def val_sequence_pattern(scene: str) -> re.Pattern[str]:
    """``<scene>_val<k>``: validation-only sequences (synthetic source)."""
    return re.compile(rf"^{re.escape(scene)}_val\d+$")


def _val_key(name: str) -> int:
    return int(re.sub(r"\D", "", name.rsplit("_val", 1)[1]))


def known_sequence(name: str) -> bool:
    """Whether ``name`` is a ViViD train/test sequence or a ``<scene>_val<k>`` sequence."""
    if any(name in TRAIN[s] or name in TEST[s] for s in SCENES):
        return True
    return any(val_sequence_pattern(s).match(name) for s in SCENES)


@dataclass
class SceneSplit:
    """The split lists of one scene type (sequence names, in upstream's list order)."""

    train: list[str]
    val: list[str]
    test: list[str]
    groups: dict[str, list[str]] = field(default_factory=dict)

    def sequences(self) -> list[str]:
        """Every sequence this scene needs extracted, without duplicates, in a stable order."""
        out: list[str] = []
        for name in [
            *self.train,
            *self.val,
            *self.test,
            *(n for g in self.groups.values() for n in g),
        ]:
            if name not in out:
                out.append(name)
        return out


def plan_splits(
    present: set[str] | list[str], protocol: str, well_lit: bool = False
) -> tuple[dict[str, SceneSplit], list[str]]:
    """Split lists per scene type for the sequences ``present`` in a dataset root.

    Args:
        present: sequence names found in the root.
        protocol: ``"default"`` or ``"paper"`` (module docstring).
        well_lit: whether the well-lit subset :data:`WELL_LIT_SEQ` will exist; it then replaces
            the full varying sequence in the ``indoor_lit`` group.

    Returns:
        ``(splits, warnings)``: the scene types that have sequences, and one message per missing
        sequence or skipped scene type.

    Raises:
        ValueError: unknown protocol; a scene type with training but no test sequences or the
            reverse; no training sequence left after holding one out for validation.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"extract.protocol: must be one of {list(PROTOCOLS)}, got {protocol!r}")
    present = set(present)
    # The well-lit subset is cut from the varying sequence, so it exists only where that does.
    lit = well_lit and VARYING_SEQ in present
    warnings: list[str] = []
    splits: dict[str, SceneSplit] = {}
    for scene in SCENES:
        missing = [n for n in (*TRAIN[scene], *TEST[scene]) if n not in present]
        train = [n for n in TRAIN[scene] if n in present]
        test = [n for n in TEST[scene] if n in present]
        vals = sorted((n for n in present if val_sequence_pattern(scene).match(n)), key=_val_key)
        if not train and not test:
            warnings.append(f"scene type '{scene}': no sequences found, skipped")
            continue
        if not train or not test:
            have, lack = ("training", "test") if train else ("test", "training")
            raise ValueError(
                f"scene type '{scene}': has {have} sequences ({', '.join(train or test)}) but no "
                f"{lack} sequences; expected some of "
                f"{', '.join(TEST[scene] if train else TRAIN[scene])}"
            )
        warnings.extend(f"sequence '{n}' not found, skipped" for n in missing)
        if protocol == "paper":
            val = [n for n in PAPER_VAL[scene] if n in present]
            if not val:
                raise ValueError(
                    f"scene type '{scene}': protocol 'paper' validates on "
                    f"{', '.join(PAPER_VAL[scene])}, none of which is present"
                )
        elif vals:
            val = vals
        else:
            holdout = DEFAULT_HOLDOUT[scene] if DEFAULT_HOLDOUT[scene] in train else train[-1]
            if len(train) < 2:
                raise ValueError(
                    f"scene type '{scene}': protocol 'default' needs validation sequences "
                    f"('{scene}_val1', ...) or a second training sequence to hold out; only "
                    f"{train[0]} is present"
                )
            val = [holdout]
            train = [n for n in train if n != holdout]
        groups: dict[str, list[str]] = {}
        for group, (group_scene, members) in TEST_GROUPS.items():
            if group_scene != scene:
                continue
            names = [WELL_LIT_SEQ if (n == VARYING_SEQ and lit) else n for n in members]
            groups[group] = [n for n in names if n in present or (lit and n == WELL_LIT_SEQ)]
            if not groups[group]:
                warnings.append(f"test group '{group}': none of its sequences found, empty")
        splits[scene] = SceneSplit(train=train, val=val, test=test, groups=groups)
    return splits, warnings


def split_files(splits: dict[str, SceneSplit]) -> dict[str, list[str]]:
    """``{file stem: sequence names}`` for every split file, e.g. ``{"train_indoor": [...]}``."""
    out: dict[str, list[str]] = {}
    for scene, split in splits.items():
        out[f"train_{scene}"] = split.train
        out[f"val_{scene}"] = split.val
        out[f"test_{scene}"] = split.test
        for group, names in split.groups.items():
            out[f"test_{group}"] = names
    return out
