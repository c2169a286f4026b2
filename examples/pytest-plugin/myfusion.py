"""A user's own fusion: the per-sample median of the channels of one axis."""

import numpy as np


def median_rate(values: np.ndarray) -> np.ndarray:
    """values [samples, channels] in rad/s -> [samples]: robust to one bad gyro."""
    return np.nanmedian(values, axis=1)
