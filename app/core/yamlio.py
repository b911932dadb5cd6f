"""Safe, strict YAML loading for every file rnav reads (settings, missions, worlds).

A file is rejected, before anything uses it, when it is too large, not UTF-8, not
well-formed YAML, uses aliases beyond a small budget (alias "bombs"), has duplicate keys,
or contains tags other than YAML's plain types. Schema validation (pydantic) then names the
field and the reason; :class:`InputError` carries the file, the field and the reason.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError


class StrictModel(BaseModel):
    """The base of every settings and input-file model: an unknown field, inf or NaN is an
    error, defaults are validated too, and a loaded document is frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, validate_default=True)


MAX_FILE_BYTES = 1 << 20  # 1 MiB: missions and settings are a few kB
MAX_ALIASES = 64
MAX_NODES = 200_000


@dataclass(frozen=True)
class FieldError:
    """One problem: ``field`` is a dotted path (``waypoints.2.north_m``) or ``""`` for the file."""

    field: str
    reason: str

    def __str__(self) -> str:
        return f"{self.field}: {self.reason}" if self.field else self.reason


class InputError(ValueError):
    """A file (or uploaded document) was rejected.

    Attributes
    ----------
    source : the file path or a label such as ``"upload"``.
    kind : what it should have been ("settings", "mission", "world").
    errors : the problems, each with the field and the reason.
    """

    def __init__(self, source: str, kind: str, errors: Iterable[FieldError]) -> None:
        self.source, self.kind, self.errors = source, kind, list(errors)
        lines = "\n".join(f"  - {e}" for e in self.errors)
        super().__init__(f"{source}: invalid {kind} file:\n{lines}")

    def as_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "kind": self.kind,
            "errors": [{"field": e.field, "reason": e.reason} for e in self.errors],
        }


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys and counts aliases and nodes."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._aliases = 0
        self._nodes = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            self._aliases += 1
            if self._aliases > MAX_ALIASES:
                raise yaml.YAMLError(f"more than {MAX_ALIASES} aliases (alias expansion is limited)")
        self._nodes += 1
        if self._nodes > MAX_NODES:
            raise yaml.YAMLError(f"more than {MAX_NODES} YAML nodes")
        return super().compose_node(parent, index)

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                hash(key)
            except TypeError as e:
                raise yaml.constructor.ConstructorError(
                    None, None, f"unhashable key {key!r}", key_node.start_mark
                ) from e
            if key in seen:
                raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def parse_yaml_text(data: bytes | str, source: str, kind: str) -> Any:
    """Parse a YAML document strictly; raises :class:`InputError` (field "") on any problem."""
    if isinstance(data, bytes):
        if len(data) > MAX_FILE_BYTES:
            raise InputError(source, kind, [FieldError("", f"larger than {MAX_FILE_BYTES} bytes")])
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as e:
            raise InputError(source, kind, [FieldError("", f"not UTF-8 text ({e.reason} at byte {e.start})")]) from e
    else:
        text = data
        if len(text.encode("utf-8", errors="surrogatepass")) > MAX_FILE_BYTES:
            raise InputError(source, kind, [FieldError("", f"larger than {MAX_FILE_BYTES} bytes")])
    if "\x00" in text:
        raise InputError(source, kind, [FieldError("", "contains a NUL character")])
    try:
        loader = _StrictLoader(text)  # the reader checks the characters here already
    except yaml.YAMLError as e:
        raise InputError(source, kind, [FieldError("", f"not valid YAML: {e}")]) from e
    try:
        doc = loader.get_single_data()
    except yaml.YAMLError as e:
        raise InputError(source, kind, [FieldError("", f"not valid YAML: {e}")]) from e
    except RecursionError as e:
        raise InputError(source, kind, [FieldError("", "nested too deeply")]) from e
    finally:
        loader.dispose()
    if _expanded_nodes(doc, MAX_NODES) > MAX_NODES:  # aliases are shared, not copied, until used
        raise InputError(source, kind, [FieldError("", f"more than {MAX_NODES} values once aliases are expanded")])
    return doc


def _expanded_nodes(doc: Any, limit: int) -> int:
    """Values in ``doc`` counting every alias use (stops counting past ``limit``)."""
    n, stack = 0, [doc]
    while stack and n <= limit:
        node = stack.pop()
        n += 1
        if isinstance(node, dict):
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)
    return n


def read_yaml_file(path: Path, kind: str) -> Any:
    """Read and parse a YAML file; missing or unreadable files are an :class:`InputError`."""
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as e:
        raise InputError(str(path), kind, [FieldError("", f"cannot read: {e.strerror}")]) from e
    return parse_yaml_text(data, str(path), kind)


def pydantic_errors(err: ValidationError) -> list[FieldError]:
    """pydantic's errors as (dotted field, reason) pairs."""
    out = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        if "input" in e and e["type"] not in ("missing", "extra_forbidden") and not isinstance(e["input"], dict):
            shown = repr(e["input"])
            msg = f"{msg} (got {shown[:60]})"
        out.append(FieldError(loc, msg))
    return out


def validate_document(model: type[BaseModel], doc: Any, source: str, kind: str) -> Any:
    """Validate a parsed document against a pydantic model; raises :class:`InputError`."""
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise InputError(
            source, kind, [FieldError("", f"expected a mapping at the top level, got {type(doc).__name__}")]
        )
    # Strict validation in JSON mode: YAML's lists become tuples and its strings paths, but
    # nothing is coerced across types (true is not 1.0, "3" is not 3, 1 is not true).
    try:
        text = json.dumps(doc, allow_nan=True)
    except (TypeError, ValueError) as e:
        raise InputError(source, kind, [FieldError("", f"unsupported value: {e}")]) from e
    try:
        return model.model_validate_json(text, strict=True)
    except ValidationError as e:
        raise InputError(source, kind, pydantic_errors(e)) from e


def resolve_profile(name_or_path: str | Path, config_dir: Path) -> Path:
    """A settings file path, or the name of a profile in ``config_dir`` (``sim`` -> ``config_dir/sim.yaml``)."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    return config_dir / f"{name_or_path}.yaml"
