"""Compile the fusion and Allan-variance kernels (``hil warm``, ``hil record --fuse``)."""

from __future__ import annotations

from pathlib import Path

from hil.errors import HilError

__all__ = ["kernel_files", "warm"]


def kernel_files(methods=None, *, fdi: bool = True) -> list[str]:
    """Source files of the kernels that fusing with ``methods`` (all when None) runs, with the
    channel monitors' (fusion/fdi.py) when ``fdi``."""
    here = Path(__file__).parent
    names = {"ekf": ["ekf_kernel.py"], "ratekf": ["ratekf_kernel.py"]}
    wanted = methods if methods is not None else ("ekf", "ratekf", "allan")
    files = [str(here / f) for m in wanted for f in names.get(m, [])]
    if methods is None:
        files.append(str(here / "allan.py"))
    if fdi:
        files.append(str(here / "fdi_kernel.py"))
    return files


def warm(methods=None, *, allan: bool = True, fdi: bool = True) -> None:
    """Fuse a few hundred emulated rows with each method (z and rate data), with the channel
    monitors once when ``fdi``, and run the Allan deviations once, so later calls load
    compiled code."""
    import numpy as np

    from fusion.api import METHODS, fuse
    from hil.emulator import EmulatedArray
    from hil.scenario import load_scenario

    z, _ = EmulatedArray(load_scenario("seed"), gyros=2, seed=1).read(400)
    rate, _ = EmulatedArray(load_scenario("static"), gyros=2, seed=1).read(400)
    for m in methods or METHODS:
        for block in (z, rate):
            try:
                fuse(block, m)
            except HilError:  # a method that does not take these units
                pass
    if fdi:
        fuse(z, "average", fdi=True)
    if allan:
        from fusion.allan import StreamingAllan, adev, mdev, mean_rows, oadev

        y = np.ascontiguousarray(rate.values[:, 0])
        for f in (oadev, adev, mdev):
            f(y, rate=100.0)
        s = StreamingAllan(100.0)
        s.update(y)
        s.result()
        mean_rows(np.ones((2, 4)), np.array([1, 0]))   # the report's subset averages and block sums
