import hil.numbacache  # noqa: F401  (sets the numba cache before numba loads)
