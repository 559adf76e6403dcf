"""Loading of hand-written TOML files (camera, marker, runway, scenario) and built-in names.

Each file format has a pydantic schema (``extra="forbid"``, so unknown keys are named); a
validation failure becomes one :class:`~datasets.errors.ConfigError` naming the file, the key and
what is wrong. Built-ins are TOML files shipped in ``datasets/builtin/<kind>/<name>.toml`` and are
parsed by exactly the same code as user files.
"""
from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import pydantic

from datasets.errors import ConfigError

M = TypeVar("M", bound=pydantic.BaseModel)

#: Largest configuration file read, bytes (the built-ins are a few kB): a bigger file is refused
#: before it is read, so a wrong path cannot exhaust memory.
MAX_CONFIG_BYTES = 4 * 1024 * 1024


class Schema(pydantic.BaseModel):
    """Base of every file schema: frozen, strict about unknown keys, no silent int->str coercion."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True, strict=False)


def builtin_names(kind: str) -> list[str]:
    """Names of the built-ins of one kind (``camera``, ``marker``, ``runway``, ``scenario``)."""
    folder = resources.files("datasets") / "builtin" / kind
    if not folder.is_dir():
        return []
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def resolve(kind: str, name_or_path: str | Path) -> tuple[str, dict[str, Any]]:
    """Find a built-in by name, else read a TOML file; return (source label, parsed table).

    Raises:
        ConfigError: unknown name, unreadable file or invalid TOML.
    """
    text = str(name_or_path)
    if kind and text in builtin_names(kind):
        res = resources.files("datasets") / "builtin" / kind / f"{text}.toml"
        return f"built-in {kind} '{text}'", _parse(f"built-in {kind} '{text}'", res.read_text())
    path = Path(text)
    if not path.is_file():
        known = ", ".join(builtin_names(kind)) or "none"
        raise ConfigError(text, "", f"no such file, and not a built-in {kind} (built-ins: {known})")
    try:
        size = path.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ConfigError(path, "", f"{size} bytes: too large for a {kind or 'configuration'} "
                              f"file (at most {MAX_CONFIG_BYTES} bytes); is this a TOML file?")
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read: {exc.strerror or exc}") from exc
    try:
        body = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"not UTF-8 text (byte {exc.start}): is this a TOML file?") from exc
    return str(path), _parse(str(path), body)


def _parse(source: str, body: str) -> dict[str, Any]:
    try:
        return tomllib.loads(body)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "", f"invalid TOML: {exc}") from exc
    except RecursionError:  # tomllib recurses once per nested array / inline table
        raise ConfigError(source, "", "invalid TOML: arrays or inline tables nested too deeply "
                          "(no runwaynav file nests more than a few levels)") from None


def validate(schema: type[M], source: str, table: Any, prefix: str = "") -> M:
    """Validate a parsed table against a schema; errors name the dotted key path."""
    try:
        return schema.model_validate(table)
    except pydantic.ValidationError as exc:
        err = exc.errors()[0]
        key = _key_path(err.get("loc", ()), prefix)
        msg = err.get("msg", "invalid value")
        if err.get("type") == "extra_forbidden":
            msg = "unknown key"
        elif err.get("type") == "missing":
            msg = "missing required key"
        else:
            msg = f"{msg} (got {err.get('input')!r})"
        more = len(exc.errors()) - 1
        if more:
            msg += f" [and {more} more problem{'s' if more > 1 else ''}]"
        raise ConfigError(source, key, msg) from None


def load(kind: str, schema: type[M], name_or_path: str | Path, prefix: str = "") -> tuple[str, M]:
    """:func:`resolve` then :func:`validate`."""
    source, table = resolve(kind, name_or_path)
    return source, validate(schema, source, table, prefix)


def _key_path(loc: tuple[Any, ...], prefix: str) -> str:
    parts: list[str] = [prefix] if prefix else []
    for item in loc:
        if isinstance(item, int) and parts:
            parts[-1] = f"{parts[-1]}[{item}]"
        else:
            parts.append(str(item))
    return ".".join(parts)
