"""Env configurations, read and checked where they enter: strict JSON, plain finite values, types as the defaults'.

An env configuration reaches advgym as text (``--env-config``, a dataset's ``meta.json``, a run's
``evaluation.json``, a ``failures.csv`` row) or as Python values (``make_domain``, a zoo run's
``env_kwargs``). Text is parsed by :func:`loads_json`: ``NaN`` and ``Infinity`` are refused (a report
that records them is not valid JSON), and so are a key given twice and nesting deeper than
:data:`MAX_DEPTH`. :func:`check_plain` applies the same rules to Python values, and
:func:`check_like_defaults` checks each value against the type of the env's own default: a bool is
not a number (``true`` is not 1.0), a string is not a pair. Durations, frequencies and counts must be
positive (:data:`POSITIVE`): a non-positive one would make every episode meaningless. An advgym domain's
constructor checks its own arguments against its type hints the same way (:func:`check_arguments`). Every message
names the field, and shows at most :data:`SHOWN` characters of the value (:func:`shown`).

Example:
    >>> loads_json('{"duration": 40}', "--env-config")
    {'duration': 40}
    >>> loads_json('{"duration": NaN}', "--env-config")
    Traceback (most recent call last):
    ...
    ValueError: --env-config field duration is NaN, not a finite number; give a finite one
    >>> check_like_defaults({"reset_noise_scale": True}, {"reset_noise_scale": 0.005}, "Hopper-v5")
    Traceback (most recent call last):
    ...
    ValueError: Hopper-v5 reset_noise_scale must be a number (default 0.005), got True

"""

from __future__ import annotations

import inspect
import json
import math
import numbers
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any

MAX_DEPTH = 20
"""The deepest nesting of lists and objects an env configuration may have (highway-env's own go 4 deep)."""

SHOWN = 200
"""At most this many characters of an offending value are shown in a message."""

POSITIVE: dict[str, tuple[type, str]] = {
    "duration": (float, "a positive number (the episode's length)"),
    "simulation_frequency": (float, "a positive number (Hz)"),
    "policy_frequency": (float, "a positive number (Hz)"),
    "vehicles_density": (float, "a positive number"),
    "reset_noise_scale": (float, "a positive number"),
    "lanes_count": (int, "a positive integer"),
    "vehicles_count": (int, "a positive integer"),
    "initial_vehicle_count": (int, "a positive integer"),
    "controlled_vehicles": (int, "a positive integer"),
    "roundabout_lanes": (int, "a positive integer"),
    "frame_skip": (int, "a positive integer"),
    "max_episode_steps": (int, "a positive integer (gym.make's time limit)"),
}
"""Keys of the stock envs' configurations (and ``gym.make``'s ``max_episode_steps``) that must be positive."""


def cut(text: str) -> str:
    """``text`` on one line, cut to :data:`SHOWN` characters (saying how long it was) so that a message stays short."""
    text = " ".join(text.split())
    if len(text) <= SHOWN:
        return text
    return f"{text[:SHOWN]}… ({len(text)} characters)"


def shown(value: Any) -> str:
    """``repr(value)`` as :func:`cut` cuts it: how a message shows an offending value."""
    return cut(repr(value))


def _at(where: str, problem: str) -> str:
    return f"{where}: {problem}" if where else problem


class _NonFinite:
    """What ``NaN``, ``Infinity`` or an overflowing number parse to, so that :func:`check_plain` names its field."""

    def __init__(self, text: str) -> None:
        self.text = text

    def __repr__(self) -> str:
        return self.text


def _finite_float(text: str) -> float | _NonFinite:
    value = float(text)
    return value if math.isfinite(value) else _NonFinite(text)


def _no_repeated_keys(where: str) -> Any:
    def build(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        seen: dict[str, Any] = {}
        for key, value in pairs:
            if key in seen:
                raise ValueError(
                    _at(
                        where,
                        f"the key {shown(key)} is given twice ({shown(seen[key])} and {shown(value)}); give it once",
                    )
                )
            seen[key] = value
        return seen

    return build


def loads_json(text: str, where: str) -> Any:
    """Parse ``text`` as strict JSON: no ``NaN``/``Infinity``, no key given twice, at most :data:`MAX_DEPTH` deep.

    Args:
        text: The JSON text.
        where: What the text is, for messages (a file's path, ``"<file> row 3: env_config"``; ``""``: nothing).

    Raises:
        ValueError: one line naming ``where`` and the problem.

    """
    try:
        value = json.loads(
            text,
            parse_constant=_NonFinite,  # refused by check_plain below, which names the field
            parse_float=_finite_float,
            object_pairs_hook=_no_repeated_keys(where),
        )
    except json.JSONDecodeError as e:
        what = f"{where} is not valid JSON" if where else "not valid JSON"
        raise ValueError(f"{what} ({e.msg} at character {e.pos}): {shown(text)}") from None
    except RecursionError:
        raise ValueError(_at(where, f"nested deeper than {MAX_DEPTH} levels; an env configuration is flat")) from None
    check_plain(value, where)
    return value


def check_plain(value: Any, where: str) -> None:
    """Refuse non-finite numbers, non-string keys and nesting deeper than :data:`MAX_DEPTH`, in one line.

    Other leaves (strings, bools, ``None``, a Python caller's objects) pass; walked without recursion.
    """
    stack: list[tuple[Any, str, int]] = [(value, "", 0)]
    while stack:
        item, field, depth = stack.pop()
        name = " ".join(part for part in (where, f"field {field}" if field else "") if part) or "the value"
        if isinstance(item, _NonFinite) or (isinstance(item, float) and not math.isfinite(item)):
            raise ValueError(f"{name} is {cut(repr(item))}, not a finite number; give a finite one")
        if not isinstance(item, (dict, list, tuple)):
            continue
        if depth >= MAX_DEPTH:
            raise ValueError(_at(where, f"nested deeper than {MAX_DEPTH} levels; an env configuration is flat"))
        if isinstance(item, dict):
            for key, inner in item.items():
                if not isinstance(key, str):
                    raise ValueError(f"{name} has the key {shown(key)}; keys are strings")
                stack.append((inner, f"{field}.{key}" if field else key, depth + 1))
        else:
            stack.extend((inner, f"{field}[{i}]", depth + 1) for i, inner in enumerate(item))


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _kind(default: Any) -> tuple[Any, str] | None:
    """(a test of a value, what it must be) for values that replace ``default``; None: anything goes."""
    if isinstance(default, bool):
        return (lambda v: isinstance(v, bool)), "true or false"
    if _is_number(default):
        return _is_number, "a number"
    if isinstance(default, str):
        return (lambda v: isinstance(v, str)), "a string"
    if isinstance(default, (list, tuple)) and default and all(_is_number(v) for v in default):
        n = len(default)
        what = "a pair of numbers [low, high]" if n == 2 else f"a list of {n} numbers"
        return (lambda v: isinstance(v, (list, tuple)) and len(v) == n and all(_is_number(c) for c in v)), what
    if isinstance(default, dict):
        return (lambda v: isinstance(v, dict)), "an object"
    return None


def check_like_defaults(config: Mapping[str, Any], defaults: Mapping[str, Any], where: str) -> None:
    """Check every value of ``config`` against the type of its default, and the :data:`POSITIVE` keys' signs.

    Types are not coerced: a bool is not a number, a number is not a bool, a string is not a pair. A
    pair of numbers named ``*_range`` must have low < high.

    Raises:
        ValueError: one line naming ``where``, the field, what it must be and (cut to :data:`SHOWN`) its value.

    """
    for key, value in config.items():
        default = defaults.get(key)
        kind = _kind(default)
        if kind is not None and not kind[0](value):
            raise ValueError(f"{where} {key} must be {kind[1]} (default {shown(default)}), got {shown(value)}")
        if key.endswith("_range") and kind is not None and kind[1].startswith("a pair") and not value[0] < value[1]:
            raise ValueError(f"{where} {key} must be [low, high] with low < high, got {shown(value)}")
    check_positive(config, where)


def check_positive(config: Mapping[str, Any], where: str) -> None:
    """Refuse a non-positive (or mistyped) duration, frequency or count of :data:`POSITIVE`, naming the field."""
    for key, (kind, what) in POSITIVE.items():
        if key not in config:
            continue
        value = config[key]
        if value is None and key == "max_episode_steps":  # gym.make's default: the env's registered limit
            continue
        right_type = _is_number(value) if kind is float else isinstance(value, int) and not isinstance(value, bool)
        if not right_type or not 0 < value < math.inf:
            raise ValueError(f"{where} {key} must be {what}, got {shown(value)}")


_SCALARS: dict[Any, tuple[Callable[[Any], bool], str, str]] = {
    float: (lambda v: isinstance(v, numbers.Real) and not isinstance(v, bool), "a number", "numbers"),
    int: (lambda v: isinstance(v, numbers.Integral) and not isinstance(v, bool), "an integer", "integers"),
    bool: (lambda v: isinstance(v, bool), "true or false", "true or false values"),
    str: (lambda v: isinstance(v, str), "a string", "strings"),
}
"""The type hints :func:`check_arguments` checks: a test of a value, what it must be (one; several)."""


def _parts(hint: Any) -> tuple[Any, tuple[Any, ...]]:
    """(the hint's kind: a scalar type, ``Sequence`` or ``Union``, its arguments); (None, ()) for one not checked."""
    if hint in _SCALARS:
        return hint, ()
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union) or (origin is Sequence and len(args) == 1):
        return origin, args
    return None, ()


def _describe(hint: Any, plural: bool = False) -> str | None:
    """What a value of type ``hint`` must be (``"null or a list of numbers"``); None for a hint not checked."""
    kind, args = _parts(hint)
    if kind in _SCALARS:
        return _SCALARS[kind][2] if plural else _SCALARS[kind][1]
    if kind is Sequence:
        inner = _describe(args[0], plural=True)
        return None if inner is None else f"{'lists' if plural else 'a list'} of {inner}"
    if kind is None:
        return None
    said = [_describe(a, plural) for a in args if a is not type(None)]
    if any(s is None for s in said):
        return None
    return " or ".join([*(["null"] if type(None) in args else []), *(s for s in said if s)])


def _fits(value: Any, hint: Any) -> bool:
    """Whether ``value`` is of type ``hint`` (one :func:`_describe` describes).

    A sequence other than a list or a tuple (a numpy array, from Python) is left to the constructor.
    """
    kind, args = _parts(hint)
    if kind in _SCALARS:
        return _SCALARS[kind][0](value)
    if kind is Sequence:
        if isinstance(value, (list, tuple)):
            return all(_fits(v, args[0]) for v in value)
        return not isinstance(value, (str, bytes, bool, numbers.Number, Mapping)) and value is not None
    return (value is None and type(None) in args) or any(_fits(value, a) for a in args if a is not type(None))


def check_arguments(function: Callable[..., Any], arguments: Mapping[str, Any], where: str) -> None:
    """Check each of a constructor's ``arguments`` against its type hint: a bool is not a number, a number not a bool.

    The rule of :func:`check_like_defaults`, for an advgym domain's own arguments: ``float`` takes a number (an
    int too) but not ``true``, ``int`` an integer but not ``true``, ``bool`` only ``true``/``false``, ``str`` a
    string; ``X | None`` also null, ``Sequence[X]`` a list of them. Other hints are left to the constructor.

    Args:
        function: The constructor (its type hints and defaults are read).
        arguments: Its arguments by name (``locals()`` at its first line; names without a hint are skipped).
        where: The domain as the message names it (``"advgym/HumanoidStand-v0"``).

    Raises:
        ValueError: one line naming ``where``, the field, what it must be, its default and (cut) its value.

    """
    hints = typing.get_type_hints(function)
    parameters = inspect.signature(function).parameters
    for name, value in arguments.items():
        if name not in hints or name not in parameters or name == "return":
            continue
        what = _describe(hints[name])
        if what is not None and not _fits(value, hints[name]):
            default = parameters[name].default
            said = "" if default is inspect.Parameter.empty else f" (default {shown(default)})"
            raise ValueError(f"{where} {name} must be {what}{said}, got {shown(value)}")
