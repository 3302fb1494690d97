"""Render the library's reStructuredText docstring idioms as Markdown in the API reference (a griffe extension).

The docstrings are Google-style, written for reading in the source and in ``help()``, with three reStructuredText
idioms that Markdown would render as noise. When a package has been loaded for the reference, this rewrites every
docstring's text there (the source is untouched):

* a simple table (``=====  =====`` borders, optionally a header between the first two; a row whose first column is
  blank continues the row above) becomes a Markdown table;
* a paragraph ending in ``::`` followed by an indented block becomes the paragraph ending in ``:`` and a fenced
  code block;
* a cross-reference role (``:func:`name```, ``:class:`~pkg.Name```, ...) becomes the name as inline code (with
  ``~``, its last dotted part), so that a role naming a relative or private target cannot break the strict build.

Invariant: text outside those three forms is returned unchanged.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_BORDER = re.compile(r"^( *)=+( +=+)+ *$")
_ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|data|attr|exc|obj|const|term):`(~?)([^`]+)`")


def _columns(border: str) -> list[int]:
    """The start column of each ``=`` run of a table border."""
    return [m.start() for m in re.finditer(r"=+", border)]


def _cells(line: str, starts: list[int]) -> list[str]:
    ends = [*starts[1:], max(len(line), starts[-1] + 1)]
    return [line[a:b].strip() for a, b in zip(starts, ends, strict=True)]


def _rows(lines: list[str], starts: list[int]) -> list[list[str]]:
    rows: list[list[str]] = []
    for line in lines:
        if not line.strip():
            continue
        cells = _cells(line, starts)
        if cells[0] == "" and rows:  # a continuation line
            rows[-1] = [f"{old} {new}".strip() for old, new in zip(rows[-1], cells, strict=True)]
        else:
            rows.append(cells)
    return rows


def _markdown_row(indent: str, cells: list[str]) -> str:
    return indent + "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"


def tables(text: str) -> str:
    """Every reStructuredText simple table of ``text`` as a Markdown table."""
    lines, out, i = text.split("\n"), [], 0
    while i < len(lines):
        match = _BORDER.match(lines[i])
        if not match:
            out.append(lines[i])
            i += 1
            continue
        borders, j = [i], i + 1
        while j < len(lines) and len(borders) < 3:
            if _BORDER.match(lines[j]):
                borders.append(j)
                if j + 1 >= len(lines) or not lines[j + 1].strip():
                    break
            j += 1
        if len(borders) < 2:
            out.append(lines[i])
            i += 1
            continue
        starts, indent = _columns(lines[i]), match.group(1)
        if len(borders) == 3:
            header_rows = _rows(lines[borders[0] + 1 : borders[1]], starts)
            header = [" ".join(filter(None, col)) for col in zip(*header_rows, strict=True)]
            body = _rows(lines[borders[1] + 1 : borders[2]], starts)
        else:
            header, body = [""] * len(starts), _rows(lines[borders[0] + 1 : borders[1]], starts)
        out += [_markdown_row(indent, header), indent + "|" + "---|" * len(starts)]
        out += [_markdown_row(indent, row) for row in body]
        i = borders[-1] + 1
    return "\n".join(out)


def literal_blocks(text: str) -> str:
    """Every ``::``-introduced indented block of ``text`` as a fenced code block."""
    lines, out, i = text.split("\n"), [], 0
    while i < len(lines):
        line = lines[i]
        if not line.rstrip().endswith("::"):
            out.append(line)
            i += 1
            continue
        base = len(line) - len(line.lstrip())
        j = i + 1
        while j < len(lines) and not lines[j].strip():
            j += 1
        if j >= len(lines) or len(lines[j]) - len(lines[j].lstrip()) <= base:
            out.append(line)
            i += 1
            continue
        block, k = [], j
        while k < len(lines) and (not lines[k].strip() or len(lines[k]) - len(lines[k].lstrip()) > base):
            block.append(lines[k])
            k += 1
        while block and not block[-1].strip():
            block.pop()
        depth = min(len(b) - len(b.lstrip()) for b in block if b.strip())
        head = line.rstrip()[:-2].rstrip()
        pad = " " * base
        out += ([f"{head}:"] if head.strip() else []) + ["", f"{pad}```python"]
        out += [pad + b[depth:] if b.strip() else "" for b in block] + [f"{pad}```", ""]
        i = k
    return "\n".join(out)


def roles(text: str) -> str:
    """Every cross-reference role of ``text`` as inline code of the name it names."""
    return _ROLE.sub(lambda m: f"`{m.group(2).split('.')[-1] if m.group(1) else m.group(2).lstrip('.')}`", text)


def to_markdown(text: str) -> str:
    """``text`` with its tables, literal blocks and roles in Markdown (tables first: roles change column widths)."""
    return roles(literal_blocks(tables(text)))


class RstToMarkdown(griffe.Extension):
    """Rewrites every docstring of a loaded package with :func:`to_markdown`."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        stack: list[griffe.Object] = [pkg]
        while stack:
            obj = stack.pop()
            if obj.docstring is not None:
                obj.docstring.value = to_markdown(obj.docstring.value)
            stack += [m for m in obj.members.values() if not m.is_alias]
