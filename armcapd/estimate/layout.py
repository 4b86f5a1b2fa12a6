"""Named blocks of a flat float64 array, generated from one table (the kernels' params and state).

A :class:`Layout` is built from rows ``(name, size, unit, meaning)``; each name gets the offset of
its block, in table order. :meth:`Layout.constants` gives them as ``{prefix + NAME: offset}``
plus ``prefix + "SIZE"``, for a kernel module to bind as module-level ints, which numba reads
as compile-time constants (no cost at run time); :meth:`Layout.table` documents them.
"""

from __future__ import annotations


class Layout:
    """``Layout(prefix, rows)``: rows of (name, size, unit, meaning); offsets in row order."""

    def __init__(self, prefix: str, rows):
        self.prefix = prefix
        self.rows = tuple(rows)
        self.offsets: dict[str, int] = {}
        off = 0
        for name, size, _unit, _meaning in self.rows:
            if name in self.offsets:
                raise ValueError(f"layout {prefix}: {name} twice")
            self.offsets[name] = off
            off += size
        self.size = off

    def constants(self) -> dict[str, int]:
        """``{prefix + name: offset}`` and ``prefix + "SIZE"``: the array's length."""
        out = {self.prefix + name: off for name, off in self.offsets.items()}
        out[self.prefix + "SIZE"] = self.size
        return out

    def table(self) -> str:
        """The layout as text: offset, size, name, unit, meaning, one block a line."""
        return "\n".join(f"    {self.offsets[name]:3d} {size:3d}  {self.prefix}{name:10s} "
                         f"{unit:9s} {meaning}" for name, size, unit, meaning in self.rows)
