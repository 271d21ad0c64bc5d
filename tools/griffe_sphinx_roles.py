"""A griffe extension for the documentation site (mkdocs.yml): the docstrings' Sphinx roles
(:func:`simulate`, :class:`~apmpc.loop.protocol.ReportAt`, :mod:`apmpc.numerics.solvers`, ...)
become cross-references, and reST's ``text::`` literal-block marker a plain colon.

A role's target is resolved in the scope of the object whose docstring holds it (``decide`` in a
method of a strategy is that strategy's ``decide``), then rendered as an optional autoref: a link
where the target is documented on the site, plain code where it is not (a private helper, an
object of a module the reference does not render).  The roles were plain text before the site
existed, so an unresolved one is not an error; Markdown cross-references (``[x][apmpc.x]``)
stay strict.  The number of roles and of unresolved targets is logged at INFO level
(``mkdocs build -v``).
"""

from __future__ import annotations

import html
import logging
import re
from typing import Any

import griffe

_log = logging.getLogger("mkdocs.plugins.apmpc.sphinx_roles")

ROLE = re.compile(r":(?:py:)?(func|class|mod|meth|attr|data|exc|obj|const):`(~?)([^`<>]+)`")
LITERAL_MARKER = re.compile(r"(?<=\S)::\n(?=\n[ \t]+\S)")


def _resolve(obj: griffe.Object, target: str) -> str | None:
    """The full path of ``target`` seen from ``obj``'s scope, or None."""
    if target.startswith("apmpc."):
        return target
    head, _, rest = target.partition(".")
    scope: griffe.Object | None = obj
    while scope is not None:
        try:
            full = scope.resolve(head)
        except (griffe.NameResolutionError, AttributeError, KeyError):
            scope = scope.parent
            continue
        return f"{full}.{rest}" if rest else full
    return None


class SphinxRoles(griffe.Extension):
    """Rewrite the Sphinx roles of every docstring of the package as optional autorefs."""

    def __init__(self) -> None:
        super().__init__()
        self.roles = 0
        self.unresolved: set[str] = set()

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        """Rewrite the docstrings of ``pkg`` and of everything in it, once it is loaded."""
        self._walk(pkg, set())
        _log.info("apmpc docstrings: %d Sphinx roles, %d distinct targets not resolved in "
                  "scope", self.roles, len(self.unresolved))

    def _walk(self, obj: griffe.Object, seen: set[str]) -> None:
        if obj.path in seen:
            return
        seen.add(obj.path)
        if obj.docstring is not None:
            obj.docstring.value = self._rewrite(obj, obj.docstring.value)
        for member in obj.members.values():
            if not member.is_alias:
                self._walk(member, seen)  # type: ignore[arg-type]

    def _rewrite(self, obj: griffe.Object, text: str) -> str:
        def replace(match: re.Match[str]) -> str:
            self.roles += 1
            short, target = match.group(2) == "~", re.sub(r"\s+", "", match.group(3))
            title = target.rsplit(".", 1)[-1] if short else target
            full = _resolve(obj, target)
            if full is None:
                self.unresolved.add(target)
                _log.debug("%s: Sphinx role target %r not resolved", obj.path, target)
                full = target
            return (f'<autoref identifier="{html.escape(full)}" optional>'
                    f"<code>{html.escape(title)}</code></autoref>")

        return LITERAL_MARKER.sub(":\n", ROLE.sub(replace, text))
