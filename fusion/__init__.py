"""Fusion of the channels of a gyro array: averaging, the seed EKF, rate-domain Kalman filters.

``import fusion`` is light (no numba, no scipy): the names below are loaded on
first use. See docs/fusion.md.
"""

import hil.numbacache  # noqa: F401  (sets the numba cache before numba loads)

_API = ("fuse", "Fuser", "FusionResult", "METHODS", "concat_results")


def __getattr__(name):
    if name in _API:
        from fusion import api

        return getattr(api, name)
    raise AttributeError(f"module 'fusion' has no attribute {name!r}")
