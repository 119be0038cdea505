"""A command's config as data: a frozen dataclass states the command's parameters once, with each field's
help in its attribute docstring and, in its metadata, ``opt(...)`` for what a name alone cannot say (another
flag spelling, an alias, a parser from CLI text). This module reads those fields and turns configs into
JSON-able values and back: ``save_config``/``load_config`` write and read the same JSON, which is how the
launcher starts a child (``vlnav sim --config RUN_DIR/configs/sim0.json``), and ``to_argv`` gives the options
that rebuild one. vlnav.common.cli derives the typer commands from the same fields; this module needs no typer.
"""

from __future__ import annotations

import ast
import dataclasses
import enum
import functools
import inspect
import json
import sys
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, Union

from vlnav.common.errors import UserError, VlnavError

# --- field metadata -------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Opt:
    """How one config field appears on the command line (everything optional)."""

    flag: str | None = None
    """The option's name; default ``--field-name``."""
    aliases: tuple[str, ...] = ()
    """Other accepted spellings (e.g. ``--color-only`` beside ``--colour-only``)."""
    parse: Callable[[Any], Any] | None = None
    """CLI value -> field value (e.g. ``["a=1"]`` -> ``(("a", 1),)``); the CLI type is then ``cli_type``."""
    cli_type: Any = None
    """Type of the CLI value when ``parse`` is given (default str, or list[str] for a tuple field)."""
    positional: bool = False
    """An argument instead of an option."""
    envvar: str | None = None
    """Environment variable read when the option is absent."""
    choices: tuple[str, ...] = ()
    """Accepted values of a text field (checked by the CLI, listed in --help)."""
    help: str | None = None
    """Help text; default the field's docstring."""
    cli: bool = True
    """False keeps the field off the command line (set by code or by --config only)."""
    fields: tuple[str, ...] | None = None
    """A section (a field whose type is another command's config, e.g. ``PipelineConfig.encoder:
    EncoderConfig``): which of its fields are options, each as ``--<section>.<flag>``; None: all of them."""
    old_flags: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """A section: (its field, the spellings that field had before it moved into the section), accepted on the
    command line only; a config file names the section's field."""


def opt(**kwargs: Any) -> dict[str, Opt]:
    """Field metadata: ``field(default=8, metadata=opt(flag="--envs"))``; a section's ``old_flags`` may be
    given as a dict."""
    if isinstance(kwargs.get("old_flags"), dict):
        kwargs["old_flags"] = tuple(kwargs["old_flags"].items())
    return {"cli": Opt(**kwargs)}


def field_opt(f: dataclasses.Field[Any]) -> Opt:
    return f.metadata.get("cli") or Opt()


def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass and its bases (the string right under ``name: type = ...``).

    Read from each class's module file, parsed once per file (:func:`_module_docs`): ``inspect.getsource``
    parses the whole module again for every class it is asked about, which cost every `vlnav` start about a
    second when all commands were registered; now only the command that runs asks (services/cli_index.py)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass):
            module = sys.modules.get(klass.__module__)
            source = getattr(module, "__file__", None)
            if source:  # none in a frozen app: help falls back to the name
                docs.update(_module_docs(source).get(klass.__qualname__, {}))
    return docs


@functools.cache
def _module_docs(path: str) -> dict[str, dict[str, str]]:
    """Qualified class name -> {field: attribute docstring} of every class in one source file."""
    try:
        tree = ast.parse(Path(path).read_bytes())
    except (OSError, SyntaxError, ValueError):
        return {}
    found: dict[str, dict[str, str]] = {}

    def visit(body: list[ast.stmt], prefix: str) -> None:
        for node in body:
            if isinstance(node, ast.ClassDef):
                qualname = prefix + node.name
                # The first definition of a name wins, as inspect.getsource found it.
                found.setdefault(qualname, _attribute_docs(node.body))
                visit(node.body, qualname + ".")
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                visit(node.body, f"{prefix}{node.name}.<locals>.")

    visit(tree.body, "")
    return found


def _attribute_docs(body: list[ast.stmt]) -> dict[str, str]:
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


def flag_of(f: dataclasses.Field[Any]) -> str:
    return field_opt(f).flag or "--" + f.name.replace("_", "-")


def cli_fields(cls: type) -> list[dataclasses.Field[Any]]:
    return [f for f in dataclasses.fields(cls) if f.init and field_opt(f).cli]


def default_of(f: dataclasses.Field[Any]) -> Any:
    """A field's default value (a fresh one from its factory); MISSING for a required field."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def section_class(hint: Any) -> type | None:
    """The config class of a section field, from its type hint (a dataclass), else None."""
    tp, _ = _strip_optional(hint)
    return tp if isinstance(tp, type) and dataclasses.is_dataclass(tp) else None


SECTION_SEP = "__"
"""Between a section and its field in a parameter's name (``encoder__model`` is ``--encoder.model``)."""


@dataclasses.dataclass(frozen=True)
class CliOption:
    """One option of a command: a field of its config, or a field of one of the config's sections."""

    name: str
    """The parameter's name: the field's, or ``<section>__<field>``."""
    field: dataclasses.Field[Any]
    owner: type
    """The class that declares ``field`` (the section's class for a section's field)."""
    flag: str
    aliases: tuple[str, ...]
    default: Any
    """What the option is when not given: the field's default, or the section default's value of it."""
    hint: Any
    """The field's resolved type (resolved once per class: get_type_hints parses every annotation of it)."""
    section: str | None = None

    @property
    def meta(self) -> Opt:
        return field_opt(self.field)


def cli_options(cls: type) -> list[CliOption]:
    """Every option of ``cls``'s command, a section's fields in the place of the section."""
    found: list[CliOption] = []
    hints = _hints(cls)
    for f in cli_fields(cls):
        sub = section_class(hints[f.name])
        if sub is None:
            found.append(CliOption(f.name, f, cls, flag_of(f), field_opt(f).aliases, default_of(f), hints[f.name]))
            continue
        meta, base, sub_hints = field_opt(f), default_of(f), _hints(sub)
        old = dict(meta.old_flags)
        for g in cli_fields(sub):
            if meta.fields is None or g.name in meta.fields:
                flag = f"{flag_of(f)}.{flag_of(g)[2:]}"
                default = getattr(base, g.name) if base is not dataclasses.MISSING else default_of(g)
                name = f"{f.name}{SECTION_SEP}{g.name}"
                found.append(CliOption(name, g, sub, flag, old.get(g.name, ()), default, sub_hints[g.name], f.name))
    return found


# --- values: JSON-able dicts <-> configs ------------------------------------------------------------------


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _strip_optional(tp: Any) -> tuple[Any, bool]:
    if typing.get_origin(tp) in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def coerce(tp: Any, value: Any) -> Any:
    """A JSON or CLI value as the field type wants it: lists become tuples, text becomes a Path or an Enum."""
    tp, optional = _strip_optional(tp)
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise UserError(f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(args[0], v) for v in value)
        if args and len(args) != len(value):
            raise UserError(f"expected {len(args)} values, got {value!r}")
        return tuple(coerce(a, v) for a, v in zip(args, value, strict=True)) if args else tuple(value)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return value if isinstance(value, tp) else tp(value)
    if tp is Path:
        return Path(value)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def to_dict(cfg: Any) -> dict[str, Any]:
    """A config as JSON-able values (tuples as lists, Paths and Enums as text)."""

    def plain(v: Any) -> Any:
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, Path):
            return str(v)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return to_dict(v)
        return v

    return {f.name: plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg) if f.init}


def build(cls: type, values: dict[str, Any]) -> Any:
    """``cls(**values)`` with values coerced to the field types; any problem is a one-line UserError."""
    hints = _hints(cls)
    known = {f.name for f in dataclasses.fields(cls) if f.init}
    values = _moved_into_sections(cls, values)
    unknown = sorted(set(values) - known)
    if unknown:
        raise UserError(f"unknown {cls.__name__} field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    presets = getattr(cls, "PRESETS", None)
    if presets is not None and "preset" in known:
        # A preset is a layer of defaults: below a config file's values and the options given.
        name = values.get("preset", next(f.default for f in dataclasses.fields(cls) if f.name == "preset"))
        values = {**presets.get(name, {}), **values}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name, value in list(values.items()):
        sub = section_class(hints[name])
        if sub is not None and isinstance(value, dict):
            # A section's values go over its default, field by field (a file may name a few of them).
            base = default_of(fields[name])
            values[name] = build(sub, {**(to_dict(base) if base is not dataclasses.MISSING else {}), **value})
    try:
        return cls(**{k: coerce(hints[k], v) for k, v in values.items()})
    except VlnavError:
        raise
    except (TypeError, ValueError) as exc:
        raise UserError(str(exc)) from None


def _moved_into_sections(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """``values`` with the keys a config had before its fields moved into sections (``cls.MOVED``, e.g.
    ``{"model": "encoder.model"}``) put where they are now: files written before the move still load."""
    moved: dict[str, str] = getattr(cls, "MOVED", {})
    values = dict(values)
    for old, new in moved.items():
        if old in values:
            section, name = new.split(".", 1)
            part = values.get(section)
            values[section] = {**(part if isinstance(part, dict) else {}), name: values.pop(old)}
    return values


def paths_in(cfg: Any, inputs: str, missing: str) -> None:
    """In a frozen config's ``__post_init__``: field ``inputs`` as a tuple of Paths and ``out`` as a Path (code
    may pass text, as the CLI and a config file do), and a ValueError ``missing`` when ``inputs`` names none."""
    object.__setattr__(cfg, inputs, tuple(Path(p) for p in getattr(cfg, inputs)))
    object.__setattr__(cfg, "out", Path(cfg.out))
    if not getattr(cfg, inputs):
        raise ValueError(missing)


def config_json(cfg: Any) -> str:
    """A resolved config as the JSON text ``save_config`` writes (its class beside its fields)."""
    kind = f"{type(cfg).__module__}.{type(cfg).__qualname__}"
    return json.dumps({"config": kind, "fields": to_dict(cfg)}, indent=2) + "\n"


def save_config(cfg: Any, path: str | Path) -> Path:
    """Write a resolved config (with its class, so a reader knows what it is) as JSON."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(config_json(cfg))
    return path


def read_values(path: str | Path) -> dict[str, Any]:
    """Field values of a config file: JSON written by ``save_config`` (or a bare object), or TOML."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"config file not found: {str(path)!r}")
    try:
        text = path.read_text()
        if path.suffix == ".toml":
            import tomllib  # only a TOML file pays for the parser

            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise UserError(f"config file {str(path)!r} does not parse: {exc}") from None
    if not isinstance(data, dict):
        raise UserError(f"config file {str(path)!r} must hold an object of field values")
    fields = data.get("fields", data) if "config" in data else data
    if not isinstance(fields, dict):
        raise UserError(f"config file {str(path)!r}: 'fields' must be an object")
    return {k.replace("-", "_"): v for k, v in fields.items()}


def load_config(cls: type, path: str | Path, **overrides: Any) -> Any:
    return build(cls, {**read_values(path), **overrides})


def to_argv(cfg: Any) -> list[str]:
    """Options that rebuild ``cfg`` from the command line (only fields that differ from their default)."""
    argv: list[str] = []
    positional: list[str] = []
    for o in cli_options(type(cfg)):
        meta = o.meta
        holder = getattr(cfg, o.section) if o.section else cfg
        value = getattr(holder, o.field.name)
        if value == o.default and not meta.positional:
            continue
        if meta.parse is not None:
            raise ValueError(f"{o.name}: a parsed field has no argv form; start the child with --config")
        plain = to_dict(holder)[o.field.name]
        tp = _strip_optional(o.hint)[0]
        if meta.positional:
            positional += [str(v) for v in plain] if isinstance(plain, list) else [str(plain)]
        elif isinstance(value, bool):
            argv.append(o.flag if value else "--no-" + o.flag[2:])
        elif isinstance(plain, list) and typing.get_origin(tp) is tuple and typing.get_args(tp)[-1] is Ellipsis:
            for v in plain:
                argv += [o.flag, str(v)]
        elif isinstance(plain, list):
            argv += [o.flag, *map(str, plain)]
        elif value is not None:
            argv += [o.flag, str(plain)]
    return positional + argv
