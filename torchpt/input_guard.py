"""One guarded way in for every reader of user files: text, lines, YAML and the exceptions
of the parsing libraries.

* :func:`read_text` decodes UTF-8 strictly; invalid bytes are an error naming the line of
  the first bad byte, and an empty file is an error on line 1.
* :func:`split_lines` counts lines as editors do: ``\\n``, ``\\r\\n`` and ``\\r`` end a
  line; ``str.splitlines`` would also split on form feeds, ``\\x1c``-``\\x1e``, ``\\x85``
  and U+2028/U+2029, so that every message after one would be a line off.
* :func:`compose_yaml` builds the node tree from libyaml's events with bounds
  (:class:`~torchpt.limits.Limits`): nesting depth, the number of values with every alias
  counted as the values it stands for (a "billion laughs" stops within the bound, in
  milliseconds), no recursive aliases, no tags beyond plain YAML's (``!!python/...`` is
  refused, never constructed), and numbers inside the float range.
* :func:`guarded` turns whatever a parsing library raises on bad bytes (RecursionError,
  MemoryError, ValueError, OverflowError, UnicodeError, yaml's and json's errors) into the
  caller's error type naming the file. It never quotes the file: a scene may name any
  file (``mtllib /etc/passwd``), and its content must not reach a message.
"""

from __future__ import annotations

import contextlib
import re
from pathlib import Path
from typing import Any, Iterator

import yaml
from yaml.error import MarkedYAMLError
from yaml.events import (AliasEvent, MappingEndEvent, MappingStartEvent, ScalarEvent, SequenceEndEvent,
                         SequenceStartEvent, StreamEndEvent)
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from torchpt.errors import TorchptError
from torchpt.limits import DEFAULT_LIMITS, Limits

_LINE_BREAK = re.compile(r"\r\n|\r|\n")
_LINE_BREAK_BYTES = re.compile(rb"\r\n|\r|\n")


def split_lines(text: str) -> list[str]:
    """The lines of ``text``, ended by ``\\n``, ``\\r\\n`` or ``\\r`` only (no final empty line)."""
    lines = _LINE_BREAK.split(text)
    if lines and lines[-1] == "":
        lines.pop()
    return lines


def line_of(data: bytes | str, offset: int) -> int:
    """1-based line (editors' counting) of position ``offset`` in ``data``."""
    pattern = _LINE_BREAK_BYTES if isinstance(data, (bytes, bytearray)) else _LINE_BREAK
    return 1 + sum(1 for _ in pattern.finditer(data, 0, offset))


def read_text(path: Path, error: type[TorchptError], *, allow_empty: bool = False, bom: bool = True) -> str:
    """The UTF-8 text of ``path``; ``error`` (a SceneError or ConfigError class) naming the
    file and line for an unreadable file, invalid UTF-8 (the line of the first bad byte),
    a NUL byte (a binary file) or, unless ``allow_empty``, a file without any text."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise _make(error, f"cannot read the file: {e.strerror or type(e).__name__}", path) from None
    try:
        text = data.decode("utf-8-sig" if bom else "utf-8")
    except UnicodeDecodeError as e:
        raise _make(error, f"not UTF-8 text: byte 0x{data[e.start]:02x} at byte offset {e.start} is invalid "
                           "(a binary file, or text in another encoding?)", path, line_of(data, e.start)) from None
    nul = text.find("\0")
    if nul >= 0:
        raise _make(error, "not a text file: it holds a NUL byte (a binary file?)", path, line_of(text, nul))
    if not allow_empty and not text.strip():
        raise _make(error, "the file is empty", path, 1)
    return text


def _make(error: type[TorchptError], message: str, path: Path | str | None, line: int | None = None) -> TorchptError:
    from torchpt.errors import SceneError

    if issubclass(error, SceneError):
        return error(message, path, line)
    where = "" if path is None else (f"{path}:{line}: " if line is not None else f"{path}: ")
    return error(where + message)


def short(text: str, n: int = 24) -> str:
    """``text`` escaped and cut to ``n`` characters, for naming a key or tag of the file
    being read (never of a file it merely names)."""
    s = text if len(text) <= n else text[:n] + "..."
    return repr(s)


_KEYWORD = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,39}")


def keyword(value: Any) -> str:
    """``value`` when it is a short keyword (letters, digits, ``_``: a glTF extension's or
    an alpha mode's name), else ``(not shown)``: the one thing a message may repeat of a
    file the scene merely names."""
    return value if isinstance(value, str) and _KEYWORD.fullmatch(value) else "(not shown)"


@contextlib.contextmanager
def guarded(path: Path | str, error: type[TorchptError], what: str = "cannot read the file") -> Iterator[None]:
    """Turn every exception a parsing library raises on bad input into ``error`` naming
    ``path``; a :class:`TorchptError` passes unchanged. The message gives the exception's
    type, never its text (which may quote the file)."""
    try:
        yield
    except TorchptError:
        raise
    except MarkedYAMLError as e:
        line = None if e.problem_mark is None else e.problem_mark.line + 1
        raise _make(error, f"{what}: invalid YAML", path, line) from None
    except RecursionError:
        raise _make(error, f"{what}: it nests too deeply", path) from None
    except MemoryError:
        raise _make(error, f"{what}: it needs more memory than this process may use", path) from None
    except (ValueError, OverflowError, UnicodeError, yaml.YAMLError, KeyError, IndexError, TypeError,
            AttributeError, EOFError, OSError) as e:
        raise _make(error, f"{what}: malformed ({type(e).__name__})", path) from None


# ---- YAML ---------------------------------------------------------------------------------------
_STD = "tag:yaml.org,2002:"
#: Explicit tags a file may carry: the plain YAML types. ``!!python/...``, ``!!binary`` and
#: every application tag are refused before anything is constructed.
ALLOWED_TAGS = frozenset(_STD + t for t in ("str", "int", "float", "bool", "null", "seq", "map", "merge"))
#: The largest finite float: a number beyond it (``1e400``) would silently become inf.
FLOAT_MAX = 1.7976931348623157e308
_NUMBER_CHARS = re.compile(r"[^0-9]")
_NUMBER_TAGS = frozenset((_STD + "int", _STD + "float"))


class BoundedComposer:
    """A YAML node tree from a loader's events, within ``limits``.

    Built once per document. Raises ``yaml.composer.ComposerError`` (a MarkedYAMLError,
    so it carries the line) naming the key path (``camera.resolution[0]``) of the value.
    """

    def __init__(self, loader: Any, limits: Limits) -> None:
        self.loader = loader
        self.limits = limits
        self.nodes = 0
        self.anchors: dict[str, Node] = {}
        self.sizes: dict[str, int] = {}
        self.open: set[str] = set()
        # The containers being composed, outermost first, with the index or key node of
        # the value inside each (kept for messages only: a scalar costs no push).
        self.stack: list[list[Any]] = []
        self.resolved: dict[tuple[str, Any], str] = {}  # (text, implicit) -> tag of short scalars

    def _where(self) -> str:
        out = ""
        shown = self.stack if len(self.stack) <= 8 else self.stack[:3] + [[None, "..."]] + self.stack[-4:]
        for _, at in shown:
            if at == "...":
                out += "..."
            elif isinstance(at, int):
                out += f"[{at}]"
            elif isinstance(at, ScalarNode):
                key = at.value if len(at.value) <= 40 else at.value[:40] + "..."
                out += key if not out else "." + key
        return f"{out}: " if out else ""

    def _fail(self, problem: str, mark) -> None:
        raise yaml.composer.ComposerError(None, None, self._where() + problem, mark)

    def _count(self, n: int, mark) -> None:
        self.nodes += n
        if self.nodes > self.limits.max_yaml_nodes:
            self._fail(f"more than {self.limits.max_yaml_nodes} values (aliases counted as the values they "
                       "repeat); raise render.limits.max_yaml_nodes if the file is meant to be this large", mark)

    def document(self) -> Node | None:
        lo = self.loader
        lo.get_event()  # stream start
        node = None
        if not lo.check_event(StreamEndEvent):
            lo.get_event()  # document start
            node = self.node(1)
            lo.get_event()  # document end
        if not lo.check_event(StreamEndEvent):
            event = lo.get_event()
            raise yaml.composer.ComposerError("expected a single document in the stream", None,
                                              "but found another document", event.start_mark)
        lo.get_event()
        return node

    def node(self, depth: int) -> Node:
        lo = self.loader
        event = lo.get_event()
        kind = event.__class__
        if kind is AliasEvent:
            anchor = event.anchor
            if anchor in self.open:
                self._fail(f"recursive alias *{short(anchor)[1:-1]} (the value contains itself)", event.start_mark)
            if anchor not in self.anchors:
                self._fail(f"undefined alias *{short(anchor)[1:-1]}", event.start_mark)
            self._count(self.sizes[anchor], event.start_mark)
            return self.anchors[anchor]
        self.nodes += 1
        if self.nodes > self.limits.max_yaml_nodes:
            self._count(0, event.start_mark)
        tag, anchor = event.tag, event.anchor
        if tag is not None and tag != "!" and tag not in ALLOWED_TAGS:
            shown = tag.replace(_STD, "!!")
            self._fail(f"the tag {short(shown, 40)} is not allowed (only plain YAML values: numbers, text, "
                       "true/false, null, lists and mappings)", event.start_mark)
        if kind is ScalarEvent and anchor is None:  # the common case, kept short
            return self._scalar(event)
        if depth > self.limits.max_nesting:
            self._fail(f"lists and mappings nest more than {self.limits.max_nesting} levels deep "
                       "(render.limits.max_nesting)", event.start_mark)
        if anchor is not None:
            if anchor in self.anchors or anchor in self.open:
                self._fail(f"duplicate anchor &{short(anchor)[1:-1]}", event.start_mark)
            self.open.add(anchor)
        start = self.nodes - 1
        if kind is ScalarEvent:
            node = self._scalar(event)
        elif kind is SequenceStartEvent:
            if tag is None or tag == "!":
                tag = lo.resolve(SequenceNode, None, event.implicit)
            node = SequenceNode(tag, [], event.start_mark, None, flow_style=event.flow_style)
            frame = [node, 0]
            self.stack.append(frame)
            append = node.value.append
            while True:
                item = lo.peek_event()
                if item.__class__ is SequenceEndEvent:
                    break
                if item.__class__ is ScalarEvent and item.anchor is None and item.tag is None:
                    # A plain scalar item (the bulk of a long list), composed inline.
                    lo.get_event()
                    self.nodes += 1
                    if self.nodes > self.limits.max_yaml_nodes:
                        self._count(0, item.start_mark)
                    append(self._scalar(item))
                else:
                    append(self.node(depth + 1))
                frame[1] += 1
            self.stack.pop()
            node.end_mark = lo.get_event().end_mark
        elif kind is MappingStartEvent:
            if tag is None or tag == "!":
                tag = lo.resolve(MappingNode, None, event.implicit)
            node = MappingNode(tag, [], event.start_mark, None, flow_style=event.flow_style)
            frame = [node, None]
            self.stack.append(frame)
            while not lo.check_event(MappingEndEvent):
                frame[1] = None
                key = self.node(depth + 1)
                frame[1] = key
                node.value.append((key, self.node(depth + 1)))
            self.stack.pop()
            node.end_mark = lo.get_event().end_mark
        else:  # pragma: no cover - the parser emits only these here
            raise yaml.composer.ComposerError(None, None, f"unexpected {kind.__name__}", event.start_mark)
        if anchor is not None:
            self.open.discard(anchor)
            self.anchors[anchor] = node
            self.sizes[anchor] = self.nodes - start
        return node

    def _scalar(self, event: ScalarEvent) -> ScalarNode:
        tag = event.tag
        if tag is None or tag == "!":
            key = (event.value, event.implicit)
            tag = self.resolved.get(key) if len(event.value) < 32 else None
            if tag is None:
                tag = self.loader.resolve(ScalarNode, event.value, event.implicit)
                if len(event.value) < 32:
                    self.resolved[key] = tag
        node = ScalarNode(tag, event.value, event.start_mark, event.end_mark, style=event.style)
        if tag in _NUMBER_TAGS:
            self._check_number(node)
        return node

    def _check_number(self, node: ScalarNode) -> None:
        if node.tag == _STD + "int":
            digits = len(_NUMBER_CHARS.sub("", node.value))
            # Python refuses to read integers of over 4300 digits; any past 309 digits is
            # beyond every float, and every number of a scene or config ends up one.
            if digits > 309 or (digits > 300 and _int_too_large(node.value)):
                self._fail(f"an integer of {digits} digits is too large (numbers must lie within "
                           f"±{FLOAT_MAX:.4g})", node.start_mark)
        elif node.tag == _STD + "float":
            text = node.value.replace("_", "").lower()
            if "inf" in text or "nan" in text:
                return
            try:
                value = float(text)
            except ValueError:
                return  # sexagesimal and other YAML 1.1 spellings: the constructor reads them
            if value in (float("inf"), float("-inf")):
                self._fail(f"the number {short(node.value)} is beyond the float range (±{FLOAT_MAX:.4g})",
                           node.start_mark)


def _int_too_large(text: str) -> bool:
    try:
        return abs(int(text.replace("_", ""), 10)) > FLOAT_MAX
    except ValueError:
        return False


def _loader_base() -> type:
    return getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class BoundedSafeLoader(_loader_base()):  # type: ignore[misc]
    """yaml's SafeLoader (libyaml's parser where available) whose documents are composed
    by :class:`BoundedComposer` within :attr:`limits`."""

    limits: Limits = DEFAULT_LIMITS

    def get_single_node(self):  # noqa: D102 - yaml's API
        return BoundedComposer(self, self.limits).document()


def _with_loader(text: str, limits: Limits | None, loader: type, read: str) -> Any:
    lo = loader(text)
    lo.limits = limits or DEFAULT_LIMITS
    try:
        return getattr(lo, read)()
    finally:
        lo.dispose()


def compose_yaml(text: str, limits: Limits | None = None, loader: type = BoundedSafeLoader) -> Node | None:
    """The root node of the YAML document ``text`` (None when it holds none), composed
    within ``limits``. Raises yaml.YAMLError subclasses carrying the line."""
    return _with_loader(text, limits, loader, "get_single_node")


def load_yaml(text: str, limits: Limits | None = None, loader: type = BoundedSafeLoader) -> Any:
    """``yaml.load(text)`` with ``loader`` (a :class:`BoundedSafeLoader` subclass), within ``limits``."""
    return _with_loader(text, limits, loader, "get_single_data")
