"""YAML loading that remembers where every key came from, so errors can name the line."""

from __future__ import annotations

import dataclasses
import logging
import re
import types
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from dagcraft.text import clean_text, clean_tree

log = logging.getLogger("dagcraft.yamlpos")

Path_ = tuple[str | int, ...]


class ConfigError(ValueError):
    """A configuration or world-spec file is invalid; the message names the file, line and key."""


@dataclass
class Located:
    """A parsed YAML document plus the line (1-based) of every mapping key and sequence item."""

    data: Any
    lines: dict[Path_, int]
    source: str
    text: str = ""

    def line(self, path: Path_) -> int | None:
        """The line of ``path``, or of its nearest ancestor that has one."""
        while path:
            if path in self.lines:
                return self.lines[path]
            path = path[:-1]
        return self.lines.get((), None)

    def error(self, path: Path_, message: str) -> ConfigError:
        where = self.source
        line = self.line(path)
        if line is not None:
            where = f"{where}:{line}"
        key = format_path(path)
        return ConfigError(f"{where}: {key + ': ' if key else ''}{message}")


def format_path(path: Path_) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _walk(node: yaml.Node, path: Path_) -> Iterator[tuple[Path_, int]]:
    yield path, node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = clean_tree(key_node.value)  # as the data has it
            yield (*path, key), key_node.start_mark.line + 1
            for sub_path, line in _walk(value_node, (*path, key)):
                if sub_path != (*path, key):
                    yield sub_path, line
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            yield from _walk(item, (*path, i))


def load_text(text: str, source: str = "<string>") -> Located:
    """Parse YAML text; a syntax error becomes a ConfigError naming the line. Every string of
    the document (keys too) is made valid UTF-8 (:func:`dagcraft.text.clean_text`): a
    ``"\\udcff"`` escape gives U+FFFD, never a str that no message can carry."""
    text = clean_text(text)
    try:
        data = clean_tree(yaml.safe_load(text))
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        line = f":{mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{source}{line}: invalid YAML: {exc.problem}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: invalid YAML: {exc}") from exc
    if node is not None:
        _reject_duplicate_keys(node, source, ())
    lines = dict(_walk(node, ())) if node is not None else {}
    return Located(data=data, lines=lines, source=source, text=text)


def _reject_duplicate_keys(node: yaml.Node, source: str, path: Path_) -> None:
    """PyYAML keeps the last of two equal keys silently; a config with one is an error."""
    if isinstance(node, yaml.MappingNode):
        seen: dict[str, int] = {}
        for key_node, value_node in node.value:
            key = key_node.value
            line = key_node.start_mark.line + 1
            if key in seen:
                where = format_path((*path, key))
                raise ConfigError(
                    f"{source}:{line}: {where}: duplicate key (first at line {seen[key]})"
                )
            seen[key] = line
            _reject_duplicate_keys(value_node, source, (*path, key))
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _reject_duplicate_keys(item, source, (*path, i))


def load_file(path: str | Path) -> Located:
    """Read and parse a YAML file. Bytes that are not UTF-8 are replaced by U+FFFD (logged
    once per file), so a stray Latin-1 byte in a comment or a display name does not stop a run."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    text = clean_text(raw)
    if text.encode("utf-8") != raw:
        log.warning("%s: not valid UTF-8; bytes that are not were replaced by U+FFFD", path)
    return load_text(text, source=str(path))


# ---- typed configs: YAML mapping -> dataclass -----------------------------------------------------


def build_dataclass(doc: Located, cls, data: Any = None, path: Path_ = ()):
    """``cls`` from the mapping ``data`` (default: the whole document), checking every key and
    type against the dataclass's fields (nested dataclasses, ``list[T]``, optional fields);
    errors are :class:`ConfigError` naming the file, line and key. A dataclass's own checks
    (``__post_init__`` raising ValueError/TypeError) are reported at the key they name."""
    data = doc.data if data is None and not path else data
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise doc.error(path, f"expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in names:
            raise doc.error((*path, key), f"unknown key (allowed: {', '.join(sorted(names))})")
        kwargs[key] = _coerce(doc, (*path, key), value, hints[key])
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:  # a section's own checks (__post_init__)
        # name the key the message is about when it names one (the line is the key's)
        text = str(exc)
        named = [k for k in kwargs if re.search(rf"\b{re.escape(str(k))}\b", text)]
        raise doc.error((*path, named[0]) if named else path, text) from None


def _coerce(doc: Located, path: Path_, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        hint = next(a for a in args if a is not type(None))
        origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return build_dataclass(doc, hint, value, path)
    if origin is list:
        if not isinstance(value, list):
            raise doc.error(path, f"expected a list, got {value!r}")
        (item,) = typing.get_args(hint)
        return [_coerce(doc, (*path, i), v, item) for i, v in enumerate(value)]
    checks = {
        bool: (lambda v: isinstance(v, bool), "true or false"),
        int: (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
        float: (lambda v: isinstance(v, int | float) and not isinstance(v, bool), "a number"),
        str: (lambda v: isinstance(v, str), "a string"),
    }
    if hint in checks:
        ok, what = checks[hint]
        if not ok(value):
            raise doc.error(path, f"expected {what}, got {value!r}")
        return float(value) if hint is float else value
    return value  # dict and Any fields: their section's own checks validate them
