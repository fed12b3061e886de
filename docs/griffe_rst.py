"""griffe extension for the API reference: the package's docstrings are free text with some reST
roles (``:func:`x```, ``:class:`~a.b.C```, ...). mkdocstrings renders docstrings as Markdown
(``docstring_style: null``), where such a role would show as ``:func:`` followed by code. This
turns every role into a plain code span (``~`` keeps the last component, as in Sphinx) and reST's
double-backtick literals into single ones. No cross-reference links: a role's target is often
relative to its module, and an unresolved link would fail the strict build.
"""

from __future__ import annotations

import re

from griffe import Extension

_ROLE = re.compile(r":(?:py:)?(?:func|class|mod|meth|data|attr|obj|exc|const|ref):`(~?)([^`]+)`")
_LITERAL = re.compile(r"``([^`]+?)``")


def _code(m: re.Match) -> str:
    tilde, target = m.groups()
    target = target.strip()
    if "<" in target and target.endswith(">"):  # :func:`text <target>`
        target = target.split("<", 1)[0].strip()
    if tilde:
        target = target.rsplit(".", 1)[-1]
    return f"`{target}`"


def rst_to_markdown(text: str) -> str:
    return _LITERAL.sub(r"`\1`", _ROLE.sub(_code, text))


class RstRoles(Extension):
    def on_object(self, *, obj, **kwargs) -> None:  # every module, class, function, attribute
        if obj.docstring is not None:
            obj.docstring.value = rst_to_markdown(obj.docstring.value)
