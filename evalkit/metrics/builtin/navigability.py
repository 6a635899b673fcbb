"""Navigability as the field defines it: the share of free floor (a person's radius clear of walls
and furniture) reachable from the doors. Furniture piled on other furniture or pushed out of the
room frees floor and raises it: :mod:`.valid_navigable` is the score such furniture cannot inflate."""

from evalkit.metrics.builtin._plausible import LayoutMean


class Navigability(LayoutMean):
    name = "navigability"
    label = "navigability"
    better = "higher"
    describe = "navigability, the share of free floor reachable from the doors (the field's definition)"
