"""Sequence continuation: the published ``seq`` never goes back, though a device may restart
its count (a reconnect, a power cycle)."""

from __future__ import annotations

import dataclasses
import logging

log = logging.getLogger("armcapd.daemon")


class Continuation:
    """Published seq = the driver's seq + ``offset``; when a block's would not follow the last
    published one, the offset grows so that it does (the time, from the block's clock at the
    published seq, goes on with it)."""

    def __init__(self, driver_name: str):
        self.driver_name = driver_name
        self.offset = 0
        self.last: int | None = None   # the last published seq

    def __call__(self, block):
        """``block`` renumbered (the same block when nothing changes)."""
        seq0 = block.seq0 + self.offset
        if self.last is not None and seq0 <= self.last:
            self.offset += self.last + 1 - seq0
            log.warning("%s: seq went back from %d to %d; published seq continues",
                        self.driver_name, self.last, seq0)
            seq0 = self.last + 1
        self.last = seq0 + len(block) - 1
        return block if seq0 == block.seq0 else dataclasses.replace(block, seq0=seq0)

    def driver_seq(self, seq: int) -> int:
        """The driver's seq of published ``seq`` (of the current offset)."""
        return seq - self.offset
