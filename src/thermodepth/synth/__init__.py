"""Synthetic raw-thermal video in the raw ViViD layout (the default dataset, stage ``synthesize``).

Library API:

- :func:`render_sequence` — one sequence in memory (:class:`SequenceData`).
- :func:`write_dataset` — every default sequence into the raw ViViD layout, atomically.
- :func:`default_sequence_names`, :func:`parse_sequence` — which sequences exist and what they are.

``synth.layout``: ``shared_space`` (default) moves every sequence through one indoor space and one
street per dataset (:mod:`thermodepth.synth.spaces`, as ViViD was recorded); ``unseen_rooms`` gives
each sequence a room of its own (:mod:`thermodepth.synth.scenes`). docs/synth.md.
"""

from thermodepth.synth.dataset import write_dataset
from thermodepth.synth.render import SequenceData, plan_sequence, render_sequence
from thermodepth.synth.sequences import SequenceSpec, default_sequence_names, parse_sequence

__all__ = [
    "SequenceData",
    "SequenceSpec",
    "default_sequence_names",
    "parse_sequence",
    "plan_sequence",
    "render_sequence",
    "write_dataset",
]
