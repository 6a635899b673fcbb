"""The built-in metrics, one module each (:data:`evalkit.metrics.base.BUILTIN` names them). Each is a
:class:`evalkit.metrics.base.Metric` as a third-party one would be; :mod:`.common` holds what the
FID family shares."""
