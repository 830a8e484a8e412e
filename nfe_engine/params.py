"""Numbers users give (CLI text, worker JSON), checked by one rule each, whichever door they came in by.

A `Number` says what it accepts ("a seed in 0 .. 4294967295"); `parse` reads command-line text (an
argparse type), `read` a JSON parameter. Both refuse NaN, infinities and values out of bounds with a
message that names the parameter and what is accepted.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass

from .errors import NFEError


@dataclass(frozen=True)
class Number:
    kind: type  # int or float
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    what: str = "a number"

    def accepts(self, value) -> bool:
        if not math.isfinite(value):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)

    def parse(self, text: str):
        """An argparse type: the text as `kind`, within bounds."""
        try:
            value = self.kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {self.what}, got {text!r}") from None
        if not self.accepts(value):
            raise argparse.ArgumentTypeError(f"expected {self.what}, got {text}")
        return value

    def read(self, params: dict, key: str, default=None):
        """params[key] as `kind` within bounds, or `default` when absent or null."""
        value = params.get(key)
        if value is None:
            return default
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        ok = ok and (isinstance(value, int) or math.isfinite(value))
        if ok and self.kind is int:
            ok = float(value).is_integer()
        if not ok:
            kind = "a whole number" if self.kind is int else "a number"
            raise NFEError(f"{key} must be {kind}, got {json.dumps(value)[:100]}")
        value = self.kind(value)
        if not self.accepts(value):
            raise NFEError(f"{key}: expected {self.what}, got {value}")
        return value


SEED = Number(int, 0, 2**32 - 1, what="a seed in 0 .. 4294967295")
FINITE = Number(float, what="a finite number")
POSITIVE = Number(float, 0, low_open=True, what="a positive number")
STEPS = Number(int, 1, what="a whole number of steps, at least 1")
STEPS_OR_NONE = Number(int, 0, what="a whole number of steps, 0 or more")
PITCH = Number(float, -90, 90, True, True, what="a pitch in degrees, strictly between -90 and 90")
FOV = Number(float, 0, 180, True, True, what="a field of view in degrees, strictly between 0 and 180")
TRUNCATION = Number(float, 0, 2, what="a truncation in 0 .. 2")
WHOLE = Number(int, what="a whole number")
