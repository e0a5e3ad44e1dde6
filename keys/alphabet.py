"""Alphabets: how a key's continuous value becomes a small integer symbol."""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Alphabet:
    """A key's vocabulary ``{min, max, inc}``; ``names`` for categorical keys.

    Symbols are the integers ``0 .. size-1``. For a numeric key symbol ``s`` stands for the
    value ``min + s * inc``; values are clamped into ``[min, max]`` before rounding. For a
    categorical key ``names[s]`` is its label (``min=0, inc=1, max=len(names)-1``).
    """

    min: float
    max: float
    inc: float
    names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if not (self.inc > 0):
            raise ValueError(f"alphabet increment must be positive, got {self.inc}")
        if self.max < self.min:
            raise ValueError(f"alphabet max {self.max} < min {self.min}")
        if self.names is not None and len(self.names) != self.size:
            raise ValueError(f"{len(self.names)} names for an alphabet of {self.size} symbols")

    @classmethod
    def categorical(cls, names: tuple[str, ...] | list[str]) -> "Alphabet":
        names = tuple(names)
        return cls(0.0, float(len(names) - 1), 1.0, names)

    @functools.cached_property
    def size(self) -> int:
        # (worked out once: a query reads it several times per atom)
        return int(round((self.max - self.min) / self.inc)) + 1

    def symbols(self, values: np.ndarray) -> np.ndarray:
        """Map float values (any shape) to int16 symbols in ``[0, size)``; NaN -> 0."""
        v = np.nan_to_num(np.asarray(values, dtype=np.float64), nan=self.min)
        s = np.rint((np.clip(v, self.min, self.max) - self.min) / self.inc)
        return s.astype(np.int16)

    def value(self, symbol: int) -> float:
        return self.min + int(symbol) * self.inc

    def label(self, symbol: int) -> str:
        """Text form of a symbol as the query language writes it."""
        if self.names is not None:
            return self.names[int(symbol)]
        return str(int(symbol))

    def to_json(self) -> dict:
        d = {"min": self.min, "max": self.max, "inc": self.inc}
        if self.names is not None:
            d["names"] = list(self.names)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Alphabet":
        names = tuple(d["names"]) if d.get("names") is not None else None
        return cls(float(d["min"]), float(d["max"]), float(d["inc"]), names)
