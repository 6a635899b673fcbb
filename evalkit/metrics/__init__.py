"""The field's standard metrics beside the user study: FID and KID of top-down images against the
ground truth, scene classification accuracy, category KL, and geometric plausibility per layout
(navigability, valid and navigable, reachable objects, opening clearance, out-of-bounds), each with
an interval and its n.

``evalkit metrics RUN`` (:mod:`evalkit.metrics.stage`) writes ``metrics.csv`` and ``metrics/``.
Each metric is a plug-in (:mod:`evalkit.metrics.base`; the built-in ones in
:mod:`evalkit.metrics.builtin`); the ``[metrics]`` keys they share are declared in
:mod:`evalkit.metrics.options`, each metric's own in its class.
"""
