"""The CAN log of a node: every frame it sent and received, in a python-can log file.

:class:`CanLog` wraps python-can's writer chosen by suffix (``can.Logger``: ``.blf``,
``.asc``, ``.log``, ...), so ``can.LogReader`` and ``python -m can.player`` read the file.
With ``max_bytes`` it rotates by size (python-can's ``SizedRotatingLogger``): the newest
frames are always in the named file (``can.blf``), the older ones in numbered parts
(``can.000.blf``, ``can.001.blf``, ...), which :func:`log_parts` lists in order.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can

from controller.errors import ConfigError


class CanLog:
    """A python-can log writer (by suffix: ``.blf`` -> BLFWriter) that is closed exactly once.

    Use as a context manager, or call :meth:`close` (safe to call twice) from every exit
    path. ``on_message_received`` forwards to the writer until it is closed, then drops.

    BLF options: zlib level 1 (a 128 kB container then costs ~0.8 ms instead of ~2.5 ms)
    and 32 kB containers, so one flush stays well inside a 1 ms period's slack.

    Raises:
        ConfigError: the file cannot be created.
    """

    def __init__(self, path: str | Path, *, max_bytes: int = 0, **writer_kwargs: Any) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() == ".blf":
            writer_kwargs.setdefault("compression_level", 1)
            writer_kwargs.setdefault("max_container_size", 32 * 1024)
        self.max_bytes = int(max_bytes)
        try:
            if self.max_bytes > 0:
                logger = can.SizedRotatingLogger(str(self.path), max_bytes=self.max_bytes, **writer_kwargs)
                logger.namer = self._part_name
                self._writer: can.io.generic.MessageWriter | None = logger
            else:
                self._writer = can.Logger(self.path, **writer_kwargs)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot write the CAN log {self.path}: {exc}") from exc
        self.parts = 0
        """Parts rotated out so far (``can.000.blf``, ``can.001.blf``, ...; ``can.blf`` is the newest)."""
        self.frames = 0
        self._blf = self.path.suffix.lower() == ".blf"
        self._channel_ok: dict[object, bool] = {}

    def on_message_received(self, msg: can.Message) -> None:
        writer = self._writer
        if writer is None:
            return
        if self._blf and msg.channel is not None:
            ok = self._channel_ok.get(msg.channel)
            if ok is None:
                number = can.util.channel2int(msg.channel)
                ok = self._channel_ok[msg.channel] = number is not None and 0 <= number <= 0xFFFF
            if not ok:
                # BLF stores a 16-bit channel number; a name like "hil-demo-84959582" (or
                # "ws://127.0.0.1:PORT/") has none: log it on the writer's default channel.
                msg.channel = None
        writer.on_message_received(msg)
        self.frames += 1

    __call__ = on_message_received

    def _part_name(self, _default: str) -> str:
        name = self.path.with_name(f"{self.path.stem}.{self.parts:03d}{self.path.suffix}")
        self.parts += 1
        return str(name)

    @property
    def closed(self) -> bool:
        return self._writer is None

    def close(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.stop()

    def __enter__(self) -> CanLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def log_parts(path: str | Path) -> list[Path]:
    """A rotated CAN log's files, oldest first: the numbered parts, then ``path`` itself."""
    path = Path(path)
    parts = sorted(path.parent.glob(f"{path.stem}.[0-9][0-9][0-9]{path.suffix}"))
    return [*parts, path] if path.exists() else parts
