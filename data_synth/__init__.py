"""Synthetic data for gyroid: device presets and log generators.

The turntable generator here is a deliberately separate numpy implementation of seed eq. (12),
with settling and noise; it does not import `gyroid.model`, so that fits of its logs test the
model against an independent implementation.
"""

from .presets import Device, load_device, products_from_targets
from .turntable import paper_plan, turntable_log

__all__ = ["Device", "load_device", "paper_plan", "products_from_targets", "turntable_log"]
