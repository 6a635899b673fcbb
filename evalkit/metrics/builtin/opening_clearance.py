"""The share of door swings and window fronts under furniture (lower is better)."""

from evalkit.metrics.builtin._plausible import LayoutMean


class OpeningClearance(LayoutMean):
    name = "opening_clearance"
    label = "openings blocked"
    better = "lower"
    describe = "openings blocked, the share of door swings and window fronts under furniture"
