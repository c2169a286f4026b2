"""Online fusion for ``hil record --fuse``: the method's name check, its kernels,
and the recorder sink (drivers.record_run.OnlineFusion, which ``drivers``
declares and ``fusion`` implements, so neither imports the other).
"""

from __future__ import annotations

from dataclasses import dataclass

from hil.errors import BadInput

from fusion.api import METHODS
from fusion.fdi import cli_settings
from fusion.online import FusionSink
from fusion.warm import kernel_files, warm


@dataclass(frozen=True)
class RecordFusion:
    """Fuse a recording online with ``method``; ``fdi`` is ``on``/``off`` with the ``[fdi]`` of ``config``."""

    method: str
    fdi: str = "on"
    config: str = ""

    def check(self) -> None:
        if self.method not in METHODS:
            raise BadInput(f"--fuse: unknown fusion method {self.method!r} (methods: {', '.join(METHODS)})")

    def kernel_files(self) -> list[str]:
        return kernel_files((self.method,), fdi=self.fdi == "on")

    def warm(self) -> None:
        warm((self.method,), allan=False, fdi=self.fdi == "on")

    def sink(self, bench) -> FusionSink:
        """The recorder sink; ``bench`` is the loaded bench config (its text holds ``[fdi]``)."""
        return FusionSink(self.method, fdi=cli_settings(self.fdi, bench.text, self.config))


__all__ = ["RecordFusion"]
