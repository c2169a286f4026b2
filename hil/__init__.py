"""gyrobench core: truth and error models, sample blocks, the MCAP log, the recorder."""

from hil import numbacache as _numbacache  # noqa: F401  (sets the numba cache before numba loads)
