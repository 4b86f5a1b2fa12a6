"""Declared driver options: each driver class lists its keyword options in ``OPTIONS``, a table
of :class:`Option` (type, default, unit, doc, limits). The one table checks the config's
``[driver.options]`` (``armcapd config check``, with key paths), the driver's own keywords, and
parses ``armcapd run -o KEY=VALUE``; a plug-in driver declares its options the same way.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

_TYPE_WORD = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _show(v) -> str:
    name = {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "a list", dict: "a table"}.get(type(v), type(v).__name__)
    return f"{name} ({v!r})" if not isinstance(v, dict) else name


@dataclass(frozen=True)
class Option:
    """One keyword option of a driver.

    type: bool, int, float or str. default: the value when not given (None: unset).
    minimum / maximum: inclusive limits, ``above``: an exclusive lower limit (numbers only).
    words: strings accepted besides the type (``speed = "max"``). choices: the only strings a str
    option takes (empty: any), or a function returning them (read when a value is checked, so
    a driver's import stays light). hex: an int may also be given as a hexadecimal string
    (``vid = "1209"``, ``"0x1209"``). required: must be given.
    """

    type: type
    default: object = None
    unit: str = ""
    doc: str = ""
    minimum: float | None = None
    maximum: float | None = None
    above: float | None = None
    words: tuple = ()
    choices: tuple | Callable[[], tuple] = ()
    hex: bool = False
    required: bool = False

    def expected(self) -> str:
        """What a value must be, in words (``an integer in 1..255``)."""
        kind = _TYPE_WORD[self.type]
        if self.choices:
            return "one of " + ", ".join(self._choices())
        lower = self.minimum if self.type is int else self.above
        if lower == (1 if self.type is int else 0) and self.maximum is None and not self.hex:
            return f"a positive {kind.split()[1]}" + "".join(f" or {w!r}" for w in self.words)
        if self.hex:
            kind += " (or a hexadecimal string)"
        limits = []
        if self.above is not None:
            limits.append(f"> {self.above:g}")
        if self.minimum is not None and self.maximum is not None:
            limits.append(f"in {self._show(self.minimum)}..{self._show(self.maximum)}")
        elif self.minimum is not None:
            limits.append(f">= {self._show(self.minimum)}")
        elif self.maximum is not None:
            limits.append(f"<= {self._show(self.maximum)}")
        words = "".join(f" or {w!r}" for w in self.words)
        return " ".join([kind] + limits) + words

    def _choices(self) -> tuple:
        return self.choices() if callable(self.choices) else self.choices

    def _show(self, v) -> str:
        return f"{v:#x}" if self.hex else repr(v)

    def check(self, value):
        """The value, normalised (a hex string to its int, a path to its string); ValueError
        saying what is wrong."""
        if isinstance(value, str) and value in self.words:
            return value
        if self.type is str and isinstance(value, os.PathLike):
            value = os.fspath(value)
        if self.hex and isinstance(value, str):
            try:
                value = int(value, 16)
            except ValueError:
                raise ValueError(f"expected {self.expected()}, got {_show(value)}") from None
        if not _is_a(value, self.type) or (self.choices and value not in self._choices()):
            raise ValueError(f"expected {self.expected()}, got {_show(value)}")
        if self.type in (int, float):
            number = self.type(value)
            if ((self.above is not None and not number > self.above)
                    or (self.minimum is not None and number < self.minimum)
                    or (self.maximum is not None and number > self.maximum)):
                raise ValueError(f"expected {self.expected()}, got {value!r}")
            return number
        return value

    def parse(self, text: str):
        """The value of a command-line ``KEY=TEXT``, read as the declared type, then checked."""
        if text in self.words or self.type is str or self.hex:
            return self.check(text)
        try:
            if self.type is bool:
                value = {"true": True, "false": False}[text.strip().lower()]
            elif self.type is int:
                value = int(text, 0)
            else:
                value = float(text)
        except (KeyError, ValueError):
            raise ValueError(f"expected {self.expected()}, got {text!r}") from None
        return self.check(value)

    def describe(self) -> str:
        """One line: type, unit, default, what a value must be, and doc."""
        unit = f" [{self.unit}]" if self.unit else ""
        default = ("required" if self.required else "default unset" if self.default is None
                   else f"default {self._show(self.default) if self.type is int else repr(self.default)}")
        return f"{self.type.__name__}{unit}, {default} ({self.expected()}): {self.doc}"


def _is_a(value, kind) -> bool:
    """``value`` is of the option type ``kind`` (numpy numbers given from Python count; a float
    must be finite)."""
    if kind is bool or kind is str:
        return isinstance(value, kind)
    if isinstance(value, bool):
        return False
    if kind is int:
        return isinstance(value, (int, np.integer))
    return isinstance(value, (int, float, np.integer, np.floating)) and bool(np.isfinite(float(value)))


def problems(declared: dict, given: dict, prefix: str = "") -> tuple[dict, list[str]]:
    """Check ``given`` options against the ``declared`` table. Returns (values with defaults
    filled, problems), each problem one line starting with its key path (``prefix`` + key)."""
    out, found = {}, []
    for key in given:
        if key not in declared:
            found.append(f"{prefix}{key}: unknown option (known: {', '.join(declared) or 'none'})")
    for key, opt in declared.items():
        if key not in given or given[key] is None:
            if opt.required:
                found.append(f"{prefix}{key}: required ({opt.type.__name__}{', ' + opt.unit if opt.unit else ''}: {opt.doc})")
            out[key] = opt.default
            continue
        try:
            out[key] = opt.check(given[key])
        except ValueError as e:
            found.append(f"{prefix}{key}: {e}")
    return out, found


def parse_assignments(declared: dict, texts) -> dict:
    """``["KEY=VALUE", ...]`` (command line) to typed values; ValueError naming the option."""
    out = {}
    for text in texts:
        key, eq, value = text.partition("=")
        key = key.strip()
        if not eq or not key:
            raise ValueError(f"-o {text!r}: expected KEY=VALUE")
        if key not in declared:
            raise ValueError(f"-o {text}: unknown option {key!r} (known: {', '.join(declared) or 'none'})")
        try:
            out[key] = declared[key].parse(value)
        except ValueError as e:
            raise ValueError(f"-o {text}: option {key}: {e}") from None
    return out
