"""The value converters and messages behind every tissuejax configuration file.

Each converter (:func:`real`, :func:`integer`, :func:`vector`, :func:`choice`, ...) turns a raw
TOML value into a typed one or raises :class:`~tissuejax.errors.SceneError` naming the key path,
the value and what is allowed; :func:`closest` gives the "did you mean" suggestion.  The tables
themselves (valid keys, defaults, kinds) are the pydantic models of
:mod:`tissuejax.scene.schema`, whose field types wrap these converters.
"""

from __future__ import annotations

import difflib
import math
from typing import Any, Callable, Sequence

import numpy as np

from ..errors import SceneError

__all__ = [
    "boolean",
    "choice",
    "choice_message",
    "closest",
    "interval",
    "projection",
    "unknown_key_message",
    "direction",
    "identifier",
    "int_vector",
    "integer",
    "real",
    "reals",
    "sequence",
    "show",
    "string",
    "vector",
]


# ========================================================================================
# Low-level validation helpers
def show(v: Any) -> str:
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, list):
        return f"a list {v!r}" if len(repr(v)) < 60 else "a list"
    return f"{v!r} ({type(v).__name__})"


def closest(word: str, options: Sequence[str]) -> str | None:
    low = {o.lower(): o for o in options}
    hit = difflib.get_close_matches(word.lower(), list(low), n=1, cutoff=0.6)
    return low[hit[0]] if hit else None


def unknown_key_message(key: str, path: str, valid: Sequence[str]) -> str:
    full = f"{path}.{key}" if path else key
    close = closest(key, valid)
    hint = f"; did you mean {close!r}?" if close else "."
    where = f"in {path}" if path else "at the top level"
    return f"unknown key {full!r}{hint} Valid keys {where}: {', '.join(valid)}"


def choice_message(path: str, value: Any, choices: Sequence[str]) -> str:
    close = closest(str(value), choices) if isinstance(value, str) else None
    hint = f" (did you mean {close!r}?)" if close else ""
    return f"{path} must be one of {', '.join(repr(c) for c in choices)}; got {show(value)}{hint}"


def interval(spec: str) -> tuple[float, float, bool, bool]:
    lo, hi = (float(p) for p in spec[1:-1].split(","))
    return lo, hi, spec[0] == "[", spec[-1] == "]"


def interval_words(spec: str) -> str:
    lo, hi, lo_in, hi_in = interval(spec)
    if math.isinf(hi) and not math.isinf(lo):
        return f"{'>=' if lo_in else '>'} {lo:g}"
    if math.isinf(lo) and not math.isinf(hi):
        return f"{'<=' if hi_in else '<'} {hi:g}"
    return f"in {spec}"


def real(spec: str = "(-inf, inf)", *, allow_inf: bool = False) -> Callable[[Any, str], float]:
    """Converter: a (finite, unless ``allow_inf``) number within the interval ``spec``."""
    lo, hi, lo_in, hi_in = interval(spec)

    def conv(v: Any, path: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SceneError(f"{path} must be a number, got {show(v)}")
        v = float(v)
        if math.isnan(v) or (math.isinf(v) and not allow_inf):
            raise SceneError(f"{path} must be a finite number, got {v}")
        ok = (v >= lo if lo_in else v > lo) and (v <= hi if hi_in else v < hi)
        if not ok and not (allow_inf and math.isinf(v)):
            raise SceneError(f"{path} must be {interval_words(spec)}, got {v:g}")
        return v

    return conv


def integer(minimum: int | None = None) -> Callable[[Any, str], int]:
    def conv(v: Any, path: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise SceneError(f"{path} must be an integer, got {show(v)}")
        if minimum is not None and v < minimum:
            raise SceneError(f"{path} must be >= {minimum}, got {v}")
        return int(v)

    return conv


def boolean(v: Any, path: str) -> bool:
    if not isinstance(v, bool):
        raise SceneError(f"{path} must be true or false, got {show(v)}")
    return v


def projection(v: Any, path: str) -> bool | str:
    if isinstance(v, bool) or v == "auto":
        return v
    raise SceneError(f'{path} must be true, false or "auto" (project only where the tangent is indefinite), got {show(v)}')


def string(v: Any, path: str) -> str:
    if not isinstance(v, str):
        raise SceneError(f"{path} must be a string, got {show(v)}")
    return v


def identifier(v: Any, path: str) -> str:
    s = string(v, path)
    if not s or "/" in s or s.strip() != s:
        raise SceneError(f"{path} must be a non-empty name without '/' or surrounding spaces, got {s!r}")
    return s


def choice(choices: Sequence[str]) -> Callable[[Any, str], str]:
    def conv(v: Any, path: str) -> str:
        if not isinstance(v, str) or v not in choices:
            raise SceneError(choice_message(path, v, choices))
        return v

    return conv


def sequence(v: Any, path: str, n: int | None = None, what: str = "numbers") -> list:
    if not isinstance(v, list):
        raise SceneError(f"{path} must be a list of {n if n else ''}{' ' if n else ''}{what}, got {show(v)}")
    if n is not None and len(v) != n:
        raise SceneError(f"{path} must be a list of {n} {what}, got {len(v)} entries")
    return v


def vector(n: int = 3, spec: str = "(-inf, inf)", *, allow_inf: bool = False) -> Callable[[Any, str], tuple[float, ...]]:
    one = real(spec, allow_inf=allow_inf)

    def conv(v: Any, path: str) -> tuple[float, ...]:
        return tuple(one(x, f"{path}[{i}]") for i, x in enumerate(sequence(v, path, n)))

    return conv


def direction(v: Any, path: str) -> tuple[float, float, float]:
    d = vector(3)(v, path)
    if not np.linalg.norm(d) > 0:
        raise SceneError(f"{path} must be a non-zero direction, got {list(d)}")
    return d


def int_vector(n: int, minimum: int = 1) -> Callable[[Any, str], tuple[int, ...]]:
    one = integer(minimum)

    def conv(v: Any, path: str) -> tuple[int, ...]:
        return tuple(one(x, f"{path}[{i}]") for i, x in enumerate(sequence(v, path, n, "integers")))

    return conv


def reals(spec: str = "(-inf, inf)") -> Callable[[Any, str], tuple[float, ...]]:
    one = real(spec)

    def conv(v: Any, path: str) -> tuple[float, ...]:
        items = sequence(v, path)
        if not items:
            raise SceneError(f"{path} must not be empty")
        return tuple(one(x, f"{path}[{i}]") for i, x in enumerate(items))

    return conv
