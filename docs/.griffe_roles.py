"""A griffe extension for the API reference: the docstrings' Sphinx roles
(``:func:`jaxcast.contains```, ``:class:`~jaxcast.Rays```) become code spans, since
mkdocstrings renders docstrings as Markdown."""

from __future__ import annotations

import re

import griffe

ROLE = re.compile(r":(?:func|class|meth|mod|data|attr|obj|exc):`~?([^`]+)`")


class SphinxRolesToCode(griffe.Extension):
    def on_instance(self, *, obj, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(r"`\1`", obj.docstring.value)
