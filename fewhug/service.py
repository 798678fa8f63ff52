"""Moved to ``fewhug.node`` (the node base every role subclasses); kept while the roles move over."""

from fewhug.node import EXIT_FATAL, ROLES, Node
from fewhug.stopping import stop_on_signals


def Service(cfg, role: str, ident: str, **kwargs) -> Node:  # noqa: N802 (the old class's name)
    return Node(cfg, ident, role=role, **kwargs)


__all__ = ["EXIT_FATAL", "ROLES", "Node", "Service", "stop_on_signals"]
