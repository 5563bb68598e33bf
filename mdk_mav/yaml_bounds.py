"""``yaml.safe_load`` with bounds, for the config (issue 23): an alias bomb (9 anchors of 9 aliases, a few
hundred bytes, 9^9 values once expanded) or 5000 nested "[" (a recursive composer's RecursionError) are
one-line ConfigErrors, refused from the token stream and the composed node graph before any Python object
is built."""

from __future__ import annotations

from typing import Any

import yaml

from mdk_mav.errors import ConfigError


def _show(value: Any, limit: int = 80) -> str:
    text = str(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# A config is a few dozen keys: these bounds are far above any real one and far below what hurts.
MAX_DEPTH = 32  # nested mappings / lists
MAX_ALIASES = 100  # "*name" references
MAX_NODES = 100_000  # values after alias expansion
_OPEN = ("BlockMappingStartToken", "BlockSequenceStartToken", "FlowMappingStartToken",
         "FlowSequenceStartToken")
_CLOSE = ("BlockEndToken", "FlowMappingEndToken", "FlowSequenceEndToken")


def _loader():
    return getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml when built with it: no Python recursion


def _expanded_size(node, where: str) -> int:
    """Values in ``node`` with every alias expanded (aliases share one node object), without expanding:
    memoised per node, a cycle (an anchor used inside itself) refused."""
    sizes: dict[int, int] = {}
    busy: set[int] = set()

    def size(n) -> int:
        k = id(n)
        if k in sizes:
            return sizes[k]
        if k in busy:
            raise ConfigError(f"config: {where}: a YAML anchor is used inside itself")
        busy.add(k)
        total = 1
        if isinstance(n, yaml.SequenceNode):
            total += sum(size(v) for v in n.value)
        elif isinstance(n, yaml.MappingNode):
            total += sum(size(a) + size(b) for a, b in n.value)
        busy.discard(k)
        sizes[k] = min(total, MAX_NODES + 1)
        return sizes[k]

    return size(node)


def parse(text: str, where: str) -> Any:
    """``yaml.safe_load`` with the bounds above; ConfigError (one line) when one is exceeded."""
    depth = peak = aliases = 0
    for tok in yaml.scan(text, Loader=_loader()):
        name = type(tok).__name__
        if name in _OPEN:
            depth += 1
            if depth > MAX_DEPTH:
                raise ConfigError(f"config: {where}: nested more than {MAX_DEPTH} levels deep, not a config")
            peak = max(peak, depth)
        elif name in _CLOSE:
            depth -= 1
        elif name == "AliasToken":
            aliases += 1
            if aliases > MAX_ALIASES:
                raise ConfigError(f"config: {where}: more than {MAX_ALIASES} YAML aliases (*name), not a "
                                  "config")
    node = yaml.compose(text, Loader=_loader())
    if node is None:
        return None
    if _expanded_size(node, where) > MAX_NODES:
        raise ConfigError(f"config: {where}: YAML aliases expand to more than {MAX_NODES} values (an alias "
                          "bomb?), not a config")
    from yaml.constructor import SafeConstructor

    try:
        return SafeConstructor().construct_document(node)
    except ValueError as e:  # an integer of more than 4300 digits (Python's int() limit), a bad date
        raise ConfigError(f"config: {where}: a value YAML cannot convert ({_show(e)})") from None
