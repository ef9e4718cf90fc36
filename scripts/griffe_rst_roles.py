"""A Griffe extension for the API reference (mkdocs.yml): Sphinx roles in docstrings shown as code.

The package's docstrings name objects as Sphinx does, ``:class:`~aicbf_torch.sim.step.Plant```; Markdown
has no roles, so this rewrites each to inline code (`Plant`; the whole path without ``~``).
"""

from __future__ import annotations

import re
from typing import Any

from griffe import Extension, Object

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|data|attr|obj|exc|const):`(~?)([^`]+)`")


def _code(match: re.Match[str]) -> str:
    tilde, path = match.groups()
    return f"`{path.rsplit('.', 1)[-1] if tilde else path}`"


class RstRoles(Extension):
    """Rewrite Sphinx roles in every docstring to inline code."""

    def on_instance(self, *, obj: Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(_code, obj.docstring.value)
