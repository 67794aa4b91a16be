"""Pieces both operator wire protocols share: strict JSON, compiled schemas, Unity poses.

Pure functions, no I/O beyond reading the packaged schema files once.

* :func:`decode_json` is ``json.loads`` that refuses what Python's ``json``
  accepts but JSON does not (``NaN``, ``Infinity``, float literals that
  overflow to ``inf``) and duplicate keys.
* :class:`CompiledSchema` is a compiled draft 2020-12 validator that turns
  the first (best) violation into a :class:`RejectedMessage` with a stable
  reason.
* :func:`tracked_pose_from_unity` converts a Unity position/quaternion pair
  to robot axes through :mod:`kinematics.rotations` (the only place that
  knows the Unity convention), checking the quaternion's norm.
* The inverse (robot -> Unity, for frames sent back to the headset) is
  ``kinematics.rotations.robot_position_to_unity`` / ``robot_quaternion_to_unity``,
  re-exported here.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from functools import cache
from importlib import resources
from typing import Any

import fastjsonschema
import numpy as np
from jsonschema import Draft202012Validator
from jsonschema.exceptions import ValidationError, best_match
from numpy.typing import NDArray

from kinematics.errors import InvalidTargetError
from kinematics.rotations import (
    robot_position_to_unity,
    robot_quaternion_to_unity,
    unity_position_to_robot,
    unity_quaternion_to_robot,
)
from teleop_rt.operator import errors as R
from teleop_rt.operator.errors import RejectedMessage
from teleop_rt.operator.sample import BLEND_SHAPES, MOODS, TrackedPose

FloatArray = NDArray[np.float64]

V1_SCHEMA_FILE = "operator_v1.schema.json"
LEGACY_SCHEMA_FILE = "legacy.schema.json"

__all__ = [
    "CompiledSchema",
    "decode_json",
    "face_values",
    "load_schema",
    "mood_label",
    "robot_position_to_unity",
    "robot_quaternion_to_unity",
    "tracked_pose_from_unity",
    "unity_orientation_to_robot",
]


# ---------------------------------------------------------------- JSON


def _reject_constant(name: str) -> Any:
    raise RejectedMessage(R.NON_FINITE, f"literal {name} is not JSON")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise RejectedMessage(R.NON_FINITE, f"{text[:40]} overflows a double")
    return value


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise RejectedMessage(R.DUPLICATE_KEY, f"key {key[:40]!r} appears twice")
            seen.add(key)
    return obj


def decode_json(data: str | bytes) -> Any:
    """Parse one JSON document strictly.

    Raises:
        RejectedMessage: ``malformed json`` (syntax, invalid UTF-8, nesting too
            deep, an integer with more digits than Python converts),
            ``non-finite number`` or ``duplicate key``.
    """
    try:
        obj = json.loads(data, parse_constant=_reject_constant, parse_float=_finite_float, object_pairs_hook=_no_duplicates)
    except RejectedMessage:
        raise
    except RecursionError:
        raise RejectedMessage(R.MALFORMED_JSON, "nested too deeply") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, int digit limit
        raise RejectedMessage(R.MALFORMED_JSON, str(exc)) from None
    except TypeError as exc:
        raise RejectedMessage(R.MALFORMED_JSON, str(exc)) from None
    escaped = b"\\u" in data if isinstance(data, bytes) else "\\u" in data
    if escaped:  # only a \u escape can smuggle in a lone surrogate
        _no_lone_surrogates(obj)
    return obj


def _no_lone_surrogates(obj: Any) -> None:
    """Refuse strings that are not Unicode (a lone ``\\ud800`` escape): they cannot be encoded, logged as UTF-8 or compared."""
    stack = [obj]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            try:
                item.encode("utf-8")
            except UnicodeEncodeError:
                raise RejectedMessage(R.MALFORMED_JSON, "a string holds a lone surrogate escape (\\ud800-\\udfff): not Unicode") from None
        elif isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)


# ---------------------------------------------------------------- schemas


@cache
def load_schema(filename: str) -> dict[str, Any]:
    """The packaged schema ``teleop_rt/operator/schema/<filename>`` (parsed once, do not mutate)."""
    text = resources.files("teleop_rt.operator").joinpath("schema", filename).read_text(encoding="utf-8")
    schema: dict[str, Any] = json.loads(text)
    Draft202012Validator.check_schema(schema)
    return schema


def _reason_of(error: ValidationError) -> str:
    keyword = error.validator
    path = list(error.absolute_path)
    last = path[-1] if path else None
    if keyword == "type":
        return R.WRONG_TYPE
    if keyword == "required":
        return R.MISSING_FIELD
    if keyword in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"):
        return R.OUT_OF_RANGE
    if keyword in ("additionalProperties", "unevaluatedProperties"):
        return R.UNKNOWN_FIELD
    if keyword in ("enum", "const"):
        if last == "mood":
            return R.UNKNOWN_MOOD
        if last == "type" and len(path) == 1:
            return R.UNKNOWN_TYPE
        if last == "version" and len(path) == 1:
            return R.UNSUPPORTED_VERSION
        return R.INVALID_VALUE
    if keyword in ("minLength", "maxLength", "pattern", "minProperties", "maxProperties", "minItems", "maxItems"):
        return R.INVALID_VALUE
    return R.SCHEMA_VIOLATION


def _describe(error: ValidationError) -> str:
    where = ".".join(str(p) for p in error.absolute_path) or "(message)"
    message = error.message
    if len(message) > 120:
        message = message[:117] + "..."
    return f"{where}: {message}"


def _inline_refs(node: Any, defs: Mapping[str, Any], depth: int = 0) -> Any:
    """``node`` with every local ``{"$ref": "#/$defs/<name>"}`` replaced by the definition (recursively).

    jsonschema resolves each ``$ref`` anew on every validation, which is about
    half of its cost on our messages; our schemas are not recursive, so the
    references can be expanded once at load. Sibling keywords of a ``$ref``
    (``description``) are kept.
    """
    if depth > 32:
        raise ValueError("schema references nest too deeply (a recursive schema cannot be inlined)")
    if isinstance(node, dict):
        ref = node.get("$ref")
        if ref is not None:
            prefix = "#/$defs/"
            if not isinstance(ref, str) or not ref.startswith(prefix) or ref[len(prefix) :] not in defs:
                raise ValueError(f"only local #/$defs/ references can be inlined, got {ref!r}")
            target = _inline_refs(defs[ref[len(prefix) :]], defs, depth + 1)
            siblings = {k: _inline_refs(v, defs, depth) for k, v in node.items() if k != "$ref"}
            return {**target, **siblings}
        return {k: _inline_refs(v, defs, depth) for k, v in node.items() if k not in ("$defs", "$id")}
    if isinstance(node, list):
        return [_inline_refs(v, defs, depth) for v in node]
    return node


def _branches(schema: Mapping[str, Any]) -> dict[str, str]:
    """``{type value: definition}`` of a root of the form ``allOf: [{if: type == T, then: $ref #/$defs/D}, ...]``."""
    out: dict[str, str] = {}
    for entry in schema.get("allOf", []):
        try:
            value = entry["if"]["properties"]["type"]["const"]
            ref = entry["then"]["$ref"]
        except (KeyError, TypeError):
            continue
        if isinstance(value, str) and isinstance(ref, str) and ref.startswith("#/$defs/"):
            out[value] = ref[len("#/$defs/") :]
    return out


def _compile_fast(schema: dict[str, Any]) -> Callable[[Any], Any]:
    """A fastjsonschema validator of an inlined (``$ref``-free) schema.

    The inlined schemas use only keywords whose meaning draft-07 and draft
    2020-12 share, so they are compiled as draft-07 (fastjsonschema's newest).
    """
    return fastjsonschema.compile({**schema, "$schema": "http://json-schema.org/draft-07/schema#"})


class CompiledSchema:
    """A compiled validator for one packaged schema, or one of its ``$defs``.

    The schema is validated against the draft 2020-12 meta-schema, its local
    references are expanded once (:func:`_inline_refs`), and, where the root
    dispatches on ``"type"`` through ``allOf``/``if``/``then``, a message whose
    ``type`` is one of the branches is checked against that branch's
    definition alone: by the root's own logic that is the same verdict, at a
    quarter of the cost. Anything else (no or an unknown ``type``, not an
    object) goes through the whole root schema, which words the error.

    Args:
        filename: schema file under ``teleop_rt/operator/schema/``.
        definition: validate against ``$defs/<definition>`` instead of the root.
    """

    def __init__(self, filename: str, definition: str | None = None) -> None:
        schema = load_schema(filename)
        defs = schema.get("$defs", {})
        root = schema if definition is None else defs[definition]
        inlined_root = _inline_refs(root, defs)
        branches = {t: _inline_refs(defs[d], defs) for t, d in _branches(root).items()}
        self._validator = Draft202012Validator(inlined_root)
        self._by_type = {t: Draft202012Validator(b) for t, b in branches.items()}
        # The same schemas compiled to Python code: ~20x faster than jsonschema
        # (37 us instead of ~700 us for a v1 sample), which matters because the
        # link thread holds the interpreter lock the control loop needs. They
        # only say yes or no; jsonschema words the reason when they say no.
        self._fast = _compile_fast(inlined_root)
        self._fast_by_type = {t: _compile_fast(b) for t, b in branches.items()}

    def _kind(self, instance: Any) -> str | None:
        if self._by_type and isinstance(instance, dict):
            kind = instance.get("type")
            if isinstance(kind, str) and kind in self._by_type:
                return kind
        return None

    def _validator_for(self, instance: Any) -> Draft202012Validator:
        kind = self._kind(instance)
        return self._validator if kind is None else self._by_type[kind]

    def check(self, instance: Any) -> None:
        """Raise :class:`RejectedMessage` for the most relevant violation; return if valid."""
        kind = self._kind(instance)
        fast = self._fast if kind is None else self._fast_by_type[kind]
        try:
            fast(instance)
            return
        except fastjsonschema.JsonSchemaException:
            pass  # invalid (or so it says): let jsonschema find and word the violation
        errors = self._validator_for(instance).iter_errors(instance)
        first = next(errors, None)
        if first is None:
            return
        error = best_match([first, *errors]) or first  # best_match of a non-empty list is never None
        raise RejectedMessage(_reason_of(error), _describe(error))

    def check_without_shortcut(self, instance: Any) -> None:
        """:meth:`check` through the whole root schema (tests compare the two)."""
        error = best_match(self._validator.iter_errors(instance))
        if error is not None:
            raise RejectedMessage(_reason_of(error), _describe(error))

    def is_valid(self, instance: Any) -> bool:
        return bool(self._validator_for(instance).is_valid(instance))


# ---------------------------------------------------------------- Unity poses


def _frozen(arr: FloatArray) -> FloatArray:
    arr = np.array(arr, dtype=np.float64) + 0.0  # + 0.0 turns -0.0 into 0.0
    arr.setflags(write=False)
    return arr


def vector3(obj: Mapping[str, Any]) -> tuple[float, float, float]:
    """``{"x", "y", "z"}`` (schema-checked) as a tuple."""
    return (float(obj["x"]), float(obj["y"]), float(obj["z"]))


def quaternion4(obj: Mapping[str, Any]) -> tuple[float, float, float, float]:
    """``{"x", "y", "z", "w"}`` (schema-checked) as a tuple ``(x, y, z, w)``."""
    return (float(obj["x"]), float(obj["y"]), float(obj["z"]), float(obj["w"]))


def unity_orientation_to_robot(rotation: Mapping[str, Any], field: str) -> FloatArray:
    """A Unity quaternion object in robot axes (read-only array), norm checked.

    Raises:
        RejectedMessage: ``quaternion norm`` when its norm is not within 0.1 of 1.
    """
    try:
        # unity_quaternion_to_robot normalises through normalize_quaternion, which refuses |q| outside [0.9, 1.1].
        return _frozen(unity_quaternion_to_robot(quaternion4(rotation)))
    except InvalidTargetError as exc:
        raise RejectedMessage(R.QUATERNION_NORM, f"{field}: {exc}") from None


def tracked_pose_from_unity(position: Mapping[str, Any] | None, rotation: Mapping[str, Any], tracked: bool, field: str) -> TrackedPose:
    """A Unity position/rotation pair as a :class:`TrackedPose` in robot axes.

    ``position`` None (the legacy head, which may come without one) gives the origin.
    """
    if position is None:
        p = _frozen(np.zeros(3))
    else:
        try:
            p = _frozen(unity_position_to_robot(vector3(position)))
        except InvalidTargetError as exc:  # the schema already bounds it; kept for safety
            raise RejectedMessage(R.OUT_OF_RANGE, str(exc)) from None
    return TrackedPose(position=p, orientation=unity_orientation_to_robot(rotation, f"{field}.rotation"), tracked=bool(tracked))


def face_values(obj: Mapping[str, Any] | None) -> dict[str, float]:
    """The seven blend-shapes (schema-checked) as floats, in :data:`BLEND_SHAPES` order; ``{}`` if absent."""
    if obj is None:
        return {}
    return {name: float(obj[name]) for name in BLEND_SHAPES}


def mood_label(value: Any, *, case_insensitive: bool) -> str | None:
    """A mood string as one of :data:`MOODS`; ``None``/``""`` is no mood.

    Raises:
        RejectedMessage: ``unknown mood``.
    """
    if value is None or value == "":
        return None
    label = str(value).strip()
    if case_insensitive:
        label = label.lower()
    if label not in MOODS:
        raise RejectedMessage(R.UNKNOWN_MOOD, f"{str(value)[:40]!r} is not one of {', '.join(MOODS)}")
    return label
