"""The share of the furniture footprint area outside the floor plan (lower is better)."""

from evalkit.metrics.builtin._plausible import LayoutMean


class OutOfBounds(LayoutMean):
    name = "out_of_bounds"
    label = "out of bounds"
    better = "lower"
    describe = "out of bounds, the share of footprint area outside the floor plan"
