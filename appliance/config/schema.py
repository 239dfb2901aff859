# Strict TOML through declared keys, each with a type, a range or choices and a default (Klipper-style).
#
# A profile is described by frozen dataclasses. Each field is declared with `key(...)` (a scalar or an array
# of scalars, with range/choices/pattern) or `field(default_factory=Section, metadata=TABLE)` (a nested table;
# with default=() and annotated tuple[Section, ...], an array of tables). `load_toml(path, cls)` parses the
# file with tomllib and builds `cls`, refusing with a ProfileError that names the file, the table and the key:
#   - malformed TOML (tomllib's message carries the line and column),
#   - a key or table nobody declared (with the closest known name suggested),
#   - a value of the wrong type, out of range, not one of the choices or not matching the pattern,
#   - a required key or table that is missing,
#   - a cross-key rule of the section (its `check()` method raises Invalid(key, message)).
from __future__ import annotations

import dataclasses
import difflib
import errno
import math
import os
import re
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from appliance.errors import ProfileError

T = TypeVar("T")

_META = "appliance.config"
MAX_PROFILE_BYTES = 1 << 20  # a profile is a few kB; anything near this is not one
_SCALARS = (bool, int, float, str)
_TYPE_NAMES = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}


class Invalid(Exception):
    """Raised by a section's check() for a rule across keys; the loader turns it into a ProfileError.

    key is a key of the checked section, or of its sub-table `table` (for rules across tables); the key's
    value is shown unless show_value is false (for tables and arrays of tables).
    """

    def __init__(self, key: str, message: str, *, table: str = "", show_value: bool = True) -> None:
        super().__init__(message)
        self.key = key
        self.message = message
        self.table = table
        self.show_value = show_value


@dataclass(frozen=True)
class KeySpec:
    """What a key admits. Bounds apply to numbers (and to every element of a numeric array)."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple[Any, ...] | None = None
    pattern: str | None = None   # full match, for strings
    min_items: int = 0           # for arrays
    doc: str = ""


def key(default: Any = MISSING, *, gt: float | None = None, ge: float | None = None, lt: float | None = None,
        le: float | None = None, choices: tuple[Any, ...] | None = None, pattern: str | None = None,
        min_items: int = 0, doc: str = "") -> Any:
    """Declare one key of a section. No default means the key is required."""
    spec = KeySpec(gt=gt, ge=ge, lt=lt, le=le, choices=choices, pattern=pattern, min_items=min_items, doc=doc)
    if isinstance(default, list):
        default = tuple(default)
    return field(default=default, metadata={_META: spec})


# Metadata of a field that is a nested table (default_factory=Section: may be omitted when all its keys have
# defaults) or an array of tables (annotated tuple[Section, ...], default=(): omitted means none).
TABLE = types.MappingProxyType({_META: KeySpec()})


def internal(default: Any = "") -> Any:
    """A field filled by the loader (e.g. the source path), never read from the file."""
    return field(default=default, metadata={_META: None}, compare=False)


def toml_repr(value: Any) -> str:
    """A value as it would be written in TOML, for error messages."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_repr(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{...}"
    return repr(value)


def _toml_type_name(value: Any) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "table"
    return type(value).__name__  # dates and times


def _is_section(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _union_members(tp: Any) -> tuple[Any, ...] | None:
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        return typing.get_args(tp)
    return None


def _array_element(tp: Any) -> Any | None:
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return args[0]
    return None


def _requires_anything(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)
            if f.metadata.get(_META) is not None and f.default is MISSING and f.default_factory is MISSING]


class _Loader:
    """Builds sections of one file; `where` is the dotted table path used in messages."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, message: str) -> typing.NoReturn:
        prefix = f"{self.source}: [{where}] " if where else f"{self.source}: "
        raise ProfileError(prefix + message)

    def build(self, cls: type[T], raw: dict[str, Any], where: str) -> T:
        hints = typing.get_type_hints(cls)
        declared = {f.name: f for f in dataclasses.fields(cls) if f.metadata.get(_META) is not None}
        for name, value in raw.items():
            if name in declared:
                continue
            hint = difflib.get_close_matches(name, list(declared), n=1)
            known = ", ".join(declared) or "none"
            suggestion = f"; did you mean '{hint[0]}'?" if hint else f"; known: {known}"
            if isinstance(value, dict):
                full = f"{where}.{name}" if where else name
                self.fail("", f"unknown table [{full}]{suggestion}")
            self.fail(where, f"unknown key '{name}'{suggestion}")
        kwargs: dict[str, Any] = {}
        for name, f in declared.items():
            tp = hints[name]
            spec: KeySpec = f.metadata[_META]
            sub = f"{where}.{name}" if where else name
            if name not in raw:
                if _is_section(tp):
                    missing = _requires_anything(tp)
                    if missing:
                        self.fail("", f"missing table [{sub}] (it must set {', '.join(missing)})")
                elif f.default is MISSING and f.default_factory is MISSING:
                    self.fail(where, f"{name} is required")
                continue
            kwargs[name] = self.value(tp, spec, raw[name], where, name, sub)
        obj = cls(**kwargs)
        check = getattr(obj, "check", None)
        if check is not None:
            try:
                check()
            except Invalid as exc:
                target: Any = getattr(obj, exc.table) if exc.table else obj
                table_where = ".".join(p for p in (where, exc.table) if p)
                shown = f" = {toml_repr(getattr(target, exc.key))}" if exc.show_value else ""
                self.fail(table_where, f"{exc.key}{shown} {exc.message}")
        return obj

    def value(self, tp: Any, spec: KeySpec, value: Any, where: str, name: str, sub: str) -> Any:
        if _is_section(tp):
            if not isinstance(value, dict):
                self.fail(where, f"{name} must be a table, got {_toml_type_name(value)} {toml_repr(value)}")
            return self.build(tp, value, sub)
        element = _array_element(tp)
        if element is not None:
            if not isinstance(value, list):
                got = _toml_type_name(value)
                self.fail(where, f"{name} = {toml_repr(value)} must be an array, got {got}")
            if len(value) < spec.min_items:
                self.fail(where, f"{name} = {toml_repr(value)} must have at least {spec.min_items} item(s)")
            if _is_section(element):
                out = []
                for i, item in enumerate(value):
                    if not isinstance(item, dict):
                        self.fail(where, f"{name}[{i}] must be a table, got {_toml_type_name(item)}")
                    out.append(self.build(element, item, f"{sub}.{i + 1}"))
                return tuple(out)
            return tuple(self.scalar(element, spec, v, where, f"{name}[{i}]") for i, v in enumerate(value))
        return self.scalar(tp, spec, value, where, name)

    def scalar(self, tp: Any, spec: KeySpec, value: Any, where: str, name: str) -> Any:
        shown = f"{name} = {toml_repr(value)}"
        members = _union_members(tp) or (tp,)
        converted: Any = MISSING
        for member in members:
            is_bool = isinstance(value, bool)
            if (member is bool and is_bool) or (member is int and isinstance(value, int) and not is_bool):
                converted = value
            elif member is float and isinstance(value, int | float) and not isinstance(value, bool):
                converted = float(value)
            elif member is str and isinstance(value, str):
                converted = value
            if converted is not MISSING:
                break
        if converted is MISSING:
            wanted = " or ".join(_TYPE_NAMES.get(m, str(m)) for m in members)
            self.fail(where, f"{shown} must be {wanted}, got {_toml_type_name(value)}")
        if isinstance(converted, float) and not math.isfinite(converted):
            self.fail(where, f"{shown} must be a finite number")
        if spec.choices is not None and converted not in spec.choices:
            self.fail(where, f"{shown} must be one of {', '.join(toml_repr(c) for c in spec.choices)}")
        if isinstance(converted, int | float) and not isinstance(converted, bool):
            for bound, ok, word in ((spec.gt, lambda x, b: x > b, ">"), (spec.ge, lambda x, b: x >= b, ">="),
                                    (spec.lt, lambda x, b: x < b, "<"), (spec.le, lambda x, b: x <= b, "<=")):
                if bound is not None and not ok(converted, bound):
                    self.fail(where, f"{shown} must be {word} {bound:g}")
        pattern = spec.pattern
        if isinstance(converted, str) and pattern is not None and not re.fullmatch(pattern, converted):
            self.fail(where, f"{shown} must match {spec.pattern}")
        return converted


@dataclass(frozen=True)
class KeyInfo:
    """One declared key, for documentation and completeness checks."""

    table: str          # dotted table path; an array of tables is written "stages[]"
    name: str
    type_name: str
    required: bool
    default: Any
    spec: KeySpec

    def describe(self) -> str:
        rules = [f"{w} {b:g}" for w, b in ((">", self.spec.gt), (">=", self.spec.ge), ("<", self.spec.lt),
                                            ("<=", self.spec.le)) if b is not None]
        if self.spec.choices is not None:
            rules.append("one of " + ", ".join(toml_repr(c) for c in self.spec.choices))
        if self.spec.pattern is not None:
            rules.append(f"matching {self.spec.pattern}")
        default = "required" if self.required else f"default {toml_repr(self.default)}"
        text = f"[{self.table}] {self.name}: {self.type_name}" + (f" ({'; '.join(rules)})" if rules else "")
        return text + f", {default}" + (f" -- {self.spec.doc}" if self.spec.doc else "")


def declared_keys(cls: type, table_path: str = "") -> list[KeyInfo]:
    """Every key a top-level section class declares, depth first, in declaration order."""
    out: list[KeyInfo] = []
    hints = typing.get_type_hints(cls)
    for fld in dataclasses.fields(cls):
        spec = fld.metadata.get(_META)
        if spec is None:
            continue
        tp = hints[fld.name]
        sub = f"{table_path}.{fld.name}" if table_path else fld.name
        element = _array_element(tp)
        if _is_section(tp):
            out.extend(declared_keys(tp, sub))
        elif element is not None and _is_section(element):
            out.extend(declared_keys(element, sub + "[]"))
        else:
            scalar = element if element is not None else tp
            members = _union_members(scalar) or (scalar,)
            type_name = " or ".join(_TYPE_NAMES.get(m, str(m)) for m in members)
            if element is not None:
                type_name = f"an array of {type_name}"
            required = fld.default is MISSING and fld.default_factory is MISSING
            out.append(KeyInfo(table_path, fld.name, type_name, required,
                               None if required else fld.default, spec))
    return out


def read_text_file(path: str | os.PathLike[str], *, max_bytes: int, what: str,
                   error: Callable[[str], Exception], missing: str | None = None) -> str:
    """The whole text of a small UTF-8 file (a profile, a calibration, a users file). Any problem raises
    error("<path>: <what was wrong>"): no such file (`missing`, if given), not a regular file (a FIFO or a
    device would block the read for ever), more than max_bytes, not UTF-8, or unreadable."""
    p = Path(path)
    try:
        if not p.is_file():
            if not p.exists():
                raise FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), str(p))
            raise error(f"{p}: cannot read {what}: not a regular file")
        size = p.stat().st_size
        if size > max_bytes:
            raise error(f"{p}: {size} bytes is too large for a {what} (at most {max_bytes})")
        return p.read_bytes().decode("utf-8")
    except FileNotFoundError as exc:
        if missing is not None:
            raise error(f"{p}: {missing}") from None
        raise error(f"{p}: cannot read {what}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise error(f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    except OSError as exc:
        raise error(f"{p}: cannot read {what}: {exc.strerror or exc}") from exc


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse one TOML file; I/O and syntax errors become ProfileError naming the file (and line)."""
    p = Path(path)
    text = read_text_file(p, max_bytes=MAX_PROFILE_BYTES, what="profile", error=ProfileError)
    try:
        return tomllib.loads(text)
    except RecursionError as exc:
        raise ProfileError(f"{p}: malformed TOML: nested too deeply") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{p}: malformed TOML: {exc}") from exc


def load_toml(path: str | Path, cls: type[T]) -> T:
    """Read `path` and build the top-level section `cls`; its `source` field (if any) gets the path."""
    raw = read_toml(path)
    obj = _Loader(str(path)).build(cls, raw, "")
    if any(f.name == "source" for f in dataclasses.fields(cls)):
        obj = dataclasses.replace(obj, source=str(path))  # type: ignore[type-var]
    return obj


def build_section(cls: type[T], raw: dict[str, Any], source: str = "<memory>") -> T:
    """Build a section from an already parsed mapping (tests, defaults); same checks as load_toml."""
    return _Loader(source).build(cls, raw, "")
