"""Whether every piece of furniture with an access side can be reached from a door
(:mod:`evalkit.metrics.plausibility`), the share of layouts where it can."""

from evalkit.metrics.builtin._plausible import LayoutMean


class AccessReachable(LayoutMean):
    name = "access_reachable"
    label = "access reachable"
    better = "higher"
    describe = "access, whether every object's access side is reachable from a door"
