"""The one preset loader: rigs, scenarios, training configs and reproduction plans all load through it.

A preset is a TOML file shipped in a package folder (`PresetKind`); a user file is any `.toml` path.
Either may start with `base = "<preset name or .toml file>"`: the base is loaded first (with its own
base, to any depth; a relative file path is relative to the file that names it), then this file's
keys are merged into it (`deep_merge`: a table merges key by key, any other value replaces). A `base`
chain that comes back to itself is an error.

Every message has one form: it starts with the source (the file path, or "<kind> preset <name>"),
then the problem. An unknown preset name is a KeyError that lists the presets; an unknown key is
`check_keys`'s "unknown key(s) [...] in [table] (known: ...)". `build_dataclass` turns a table into a
typed, frozen dataclass: unknown keys refused, every value checked against its field's type.
"""
from __future__ import annotations

import copy
import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from .errors import RimrError


@dataclass(frozen=True)
class PresetKind:
    """One family of presets: `what` names it in messages; its files are `<package>/<folder>/*.toml`."""

    what: str
    package: str
    folder: str = "presets"
    error: type[RimrError] = RimrError

    def _root(self):
        return resources.files(self.package).joinpath(self.folder)

    def names(self) -> list[str]:
        """The preset names (file stems), sorted."""
        return sorted(p.name[:-5] for p in self._root().iterdir() if p.name.endswith(".toml"))

    def source(self, name: str) -> str:
        return f"{self.what} preset {name}"

    def unknown(self, name: str) -> KeyError:
        return KeyError(f"unknown {self.what} preset {name!r}; presets: {', '.join(self.names())} "
                        "(or give a path to a .toml file)")


def is_file_reference(name_or_path: str | Path) -> bool:
    """A `.toml` name or an existing file is a file; anything else names a preset (so a folder that
    happens to be called like a preset does not shadow it)."""
    path = Path(name_or_path)
    return path.suffix == ".toml" or path.is_file()


def parse_toml(text: str, source: str, error: type[RimrError] = RimrError) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{source}: not valid TOML ({exc})") from None


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """`base` with `override` merged in: tables (dicts) merge key by key, other values replace."""
    out = copy.deepcopy(dict(base))
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def check_keys(table: Mapping[str, Any], known: Iterable[str], source: str, section: str | None = None,
               error: type[RimrError] = RimrError) -> None:
    """Raise `error` naming the keys of `table` that are not `known` (in `[section]` if given)."""
    known = set(known)
    unknown = sorted(set(table) - known)
    if unknown:
        where = f" in [{section}]" if section else ""
        raise error(f"{source}: unknown key(s) {unknown}{where} (known: {', '.join(sorted(known))})")


def _read(kind: PresetKind, ref: str | Path, relative_to: Path | None,
          aliases: Callable[[str], list[str]]) -> tuple[dict[str, Any], str, Path | None]:
    """(table, source, folder of the file or None for a preset) of one link of a base chain."""
    if is_file_reference(ref):
        path = Path(ref)
        if relative_to is not None and not path.is_absolute():
            path = relative_to / path
        if not path.is_file():
            raise kind.error(f"{path}: {kind.what} file not found")
        try:
            text = path.read_text()
        except UnicodeDecodeError as exc:
            raise kind.error(f"{path}: not valid TOML ({exc})") from None
        return parse_toml(text, str(path), kind.error), str(path), path.parent
    names = kind.names()
    hit = next((n for n in aliases(str(ref)) if n in names), None)
    if hit is None:
        raise kind.unknown(str(ref))
    text = kind._root().joinpath(f"{hit}.toml").read_text()
    return parse_toml(text, kind.source(hit), kind.error), kind.source(hit), None


def load(kind: PresetKind, name_or_path: str | Path, aliases: Callable[[str], list[str]] | None = None,
         own_keys: Iterable[str] = ()) -> tuple[dict[str, Any], str]:
    """The merged table of a preset or file and its base chain (without `base`), and its source.

    `aliases(name)` gives the preset names to try, in order, for a name (default: the name itself).
    `own_keys` (e.g. "name") are taken from the named file only, never inherited from a base."""
    aliases = aliases or (lambda name: [name])
    chain: list[tuple[dict[str, Any], str]] = []
    seen: list[str] = []
    ref: str | Path | None = name_or_path
    folder: Path | None = None
    while ref is not None:
        data, source, next_folder = _read(kind, ref, folder, aliases)
        if source in seen:
            raise kind.error(f"{seen[0]}: circular 'base' chain {' -> '.join(seen + [source])}")
        seen.append(source)
        base = data.pop("base", None)
        if base is not None and (not isinstance(base, str) or not base):
            raise kind.error(f"{source}: base must name a preset or a .toml file, got {base!r}")
        if chain:
            for key in own_keys:
                data.pop(key, None)
        chain.append((data, source))
        ref, folder = base, next_folder
    merged: dict[str, Any] = {}
    for data, _ in reversed(chain):
        merged = deep_merge(merged, data)
    return merged, chain[0][1]


def _coerce(value: Any, annotation: Any, where: str, source: str, error: type[RimrError]) -> Any:
    """Check / convert one TOML value against a dataclass field annotation; `where` names the key."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], where, source, error) if len(inner) == 1 else value
    if dataclasses.is_dataclass(annotation):
        return build_dataclass(annotation, value, source, where, error)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise error(f"{source}: {where} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where, source, error) for v in value)
        if len(args) != len(value):
            raise error(f"{source}: {where} must have {len(args)} entries, got {list(value)!r}")
        return tuple(_coerce(v, a, where, source, error) for v, a in zip(value, args))
    if annotation is bool:
        if not isinstance(value, bool):
            raise error(f"{source}: {where} must be true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise error(f"{source}: {where} must be an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise error(f"{source}: {where} must be a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise error(f"{source}: {where} must be a string, got {value!r}")
        return value
    return value


def build_dataclass(cls: type, table: Any, source: str, section: str | None = None,
                    error: type[RimrError] = RimrError) -> Any:
    """`cls(**table)` after checking the keys and the type of every value (nested dataclasses too);
    an `error` raised by the dataclass's own checks gets `source` in front."""
    where = f"[{section}]" if section else "the file"
    if not isinstance(table, Mapping):
        raise error(f"{source}: {where} must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    check_keys(table, [f.name for f in dataclasses.fields(cls) if f.init], source, section, error)
    kwargs = {k: _coerce(v, hints[k], f"{section}.{k}" if section else k, source, error) for k, v in table.items()}
    try:
        return cls(**kwargs)
    except error as exc:
        if str(exc).startswith(f"{source}: "):
            raise
        raise error(f"{source}: {exc}") from None
