"""The field's standard metrics beside the user study: FID and KID of top-down images against the
ground truth, scene classification accuracy, category KL, and geometric plausibility per layout
(navigability, opening clearance, out-of-bounds), each with an interval and its n.

``evalkit metrics RUN`` (:mod:`evalkit.metrics.stage`) writes ``metrics.csv`` and ``metrics/``;
the ``[metrics]`` config keys are declared in :mod:`evalkit.metrics.options`.
"""

METRICS = ("fid", "fid_excess", "fid_inf", "kid", "sca", "ckl", "navigability", "opening_clearance", "out_of_bounds")
"""Every metric a run may ask for, in the order ``metrics.csv`` gives them."""

DEFAULT_METRICS = tuple(m for m in METRICS if m != "fid_inf")
"""What a run computes unless its ``[metrics] metrics`` says otherwise. FID∞ is there on request:
its extrapolation in 1/n needs far more images than a demo has (see :mod:`.distribution`)."""
