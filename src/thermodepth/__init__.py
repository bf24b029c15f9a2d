"""thermodepth: self-supervised depth and ego-motion from raw thermal video.

Implements Shin et al., "Maximizing Self-supervision from Thermal Image for Effective
Self-supervised Learning of Depth and Ego-motion", RA-L 2022.
"""

__version__ = "0.1.0"
