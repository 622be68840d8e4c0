"""mocap_retrieval.transforms: Beam-free cores and the Beam transforms around them.

The cores (readers, signatures) import numpy/scipy only; the Beam names are loaded on first
use, so `from mocap_retrieval.transforms import read_motion` works in a notebook without Beam.
"""

from .motion import ERROR_KINDS, Limits, Motion, MotionError
from .readers import read_motion, read_motion_bytes

__all__ = ["ERROR_KINDS", "Limits", "Motion", "MotionError", "read_motion", "read_motion_bytes"]
