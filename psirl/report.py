"""Reports: a results folder's ``report.json`` rendered as ``report.md`` and a self-contained ``report.html``.

A report is a title and a list of blocks (plain JSON, written by the experiment that made the results):

- ``{"type": "heading", "text": ..., "level": 2}``
- ``{"type": "text", "text": ...}``: a paragraph; ``**bold**`` and ```code``` are rendered in HTML
- ``{"type": "table", "caption": ..., "columns": [...], "rows": [[...], ...]}``: cells are strings
- ``{"type": "figure", "path": "figures/x.png", "caption": ...}``: a PNG, relative to the folder and inside it
  (absolute paths, ``..`` and symbolic links leading out are refused)
- ``{"type": "code", "text": ...}``: a preformatted block

:func:`write_report` renders one folder. A folder without ``report.json`` whose sub-folders have one (e.g.
``results/`` holding ``recovery/`` and ``transfer/``) gets one combined report. The HTML embeds every
figure as base64 PNG and its style inline: no external resources, readable offline. Both files are written
atomically, and every figure is checked before anything is written, so a report is never left half-made.
"""

from __future__ import annotations

import base64
import html
import json
import re
from pathlib import Path

from psirl.files import atomic_write

__all__ = [
    "MANIFEST",
    "figure_path",
    "load_manifest",
    "render_markdown",
    "render_html",
    "save_manifest",
    "write_report",
]

#: The manifest's file name inside a results folder.
MANIFEST = "report.json"
BLOCK_TYPES = ("heading", "text", "table", "figure", "code")

_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 1200px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { border-bottom: 1px solid #bbb; padding-bottom: .15em; margin-top: 1.8em; }
table { border-collapse: collapse; margin: .6em 0 1.2em; font-size: 0.92em; }
caption { text-align: left; font-weight: 600; padding-bottom: .3em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; white-space: nowrap; }
th:first-child, td:first-child { text-align: left; }
th { background: #f0f0f0; white-space: normal; }
.table-wrap { overflow-x: auto; }
tr:nth-child(even) td { background: #fafafa; }
figure { margin: 1em 0 1.6em; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #555; }
code, pre { background: #f4f4f4; border-radius: 3px; }
code { padding: 0 .25em; }
pre { padding: .6em; overflow-x: auto; }
"""


def _check_block(block: dict, where: str) -> None:
    kind = block.get("type")
    if kind not in BLOCK_TYPES:
        raise ValueError(f"{where}: block type {kind!r} is not one of {', '.join(BLOCK_TYPES)}")
    needed = {"heading": ("text",), "text": ("text",), "table": ("columns", "rows"), "figure": ("path",)}
    for field in needed.get(kind, ("text",)):
        if field not in block:
            raise ValueError(f"{where}: {kind} block has no {field!r}")
    if kind == "table":
        n = len(block["columns"])
        for i, row in enumerate(block["rows"]):
            if len(row) != n:
                raise ValueError(f"{where}: table row {i} has {len(row)} cells, the header {n}")


def figure_path(directory, relative) -> Path:
    """The file of a figure block: ``relative`` resolved inside ``directory``.

    Raises
    ------
    ValueError
        If ``relative`` is absolute or leads outside ``directory`` (through ``..`` or a symbolic link): a
        report embeds only files of its own results folder.
    """
    directory = Path(directory)
    rel = Path(str(relative))
    if rel.is_absolute():
        raise ValueError(f"report figure path {relative!r} is absolute: figures must be inside {directory}")
    path = directory / rel
    root = directory.resolve()
    if not path.resolve().is_relative_to(root):
        raise ValueError(f"report figure path {relative!r} leads outside the results folder {directory}")
    return path


def load_manifest(directory) -> dict:
    """The manifest of ``directory`` (validated), or a combined one built from its sub-folders."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"no results folder {directory}")
    path = directory / MANIFEST
    if path.exists():
        try:
            manifest = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not valid JSON: {err}") from err
        if not isinstance(manifest, dict) or "blocks" not in manifest:
            raise ValueError(f"{path} has no 'blocks' list")
        for i, block in enumerate(manifest["blocks"]):
            _check_block(block, f"{path} block {i}")
        return manifest
    parts = sorted(p for p in directory.iterdir() if (p / MANIFEST).exists())
    if not parts:
        raise FileNotFoundError(f"{directory} has no {MANIFEST}, nor any sub-folder with one")
    blocks: list[dict] = []
    for part in parts:
        sub = load_manifest(part)
        blocks.append({"type": "heading", "text": sub.get("title", part.name), "level": 2})
        for block in sub["blocks"]:
            block = dict(block)
            if block["type"] == "heading":
                block["level"] = min(int(block.get("level", 2)) + 1, 6)
            if block["type"] == "figure":
                block["path"] = f"{part.name}/{block['path']}"
            blocks.append(block)
    return {"title": f"psirl results: {', '.join(p.name for p in parts)}", "blocks": blocks}


def save_manifest(directory, title: str, blocks: list[dict]) -> Path:
    """Write ``report.json`` (validated first) into ``directory``."""
    manifest = {"title": title, "blocks": blocks}
    for i, block in enumerate(blocks):
        _check_block(block, f"block {i}")
    path = Path(directory) / MANIFEST
    return atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(manifest, indent=1, allow_nan=False)))


def _md_cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def render_markdown(manifest: dict) -> str:
    """The report as Markdown (figures as relative image links)."""
    lines = [f"# {manifest.get('title', 'psirl report')}", ""]
    for block in manifest["blocks"]:
        kind = block["type"]
        if kind == "heading":
            lines += ["#" * int(block.get("level", 2)) + " " + block["text"], ""]
        elif kind == "text":
            lines += [block["text"], ""]
        elif kind == "code":
            lines += ["```", block["text"], "```", ""]
        elif kind == "table":
            if block.get("caption"):
                lines += [f"*{block['caption']}*", ""]
            lines.append("| " + " | ".join(_md_cell(c) for c in block["columns"]) + " |")
            lines.append("|" + "---|" * len(block["columns"]))
            lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block["rows"]]
            lines.append("")
        elif kind == "figure":
            lines += [f"![{block.get('caption', '')}]({block['path']})", ""]
            if block.get("caption"):
                lines += [f"*{block['caption']}*", ""]
    return "\n".join(lines)


def _inline(text: str) -> str:
    """HTML-escape, then ``**bold**`` and ```code```."""
    out = html.escape(str(text), quote=False)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    return re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", out)


def render_html(manifest: dict, directory) -> str:
    """The report as one HTML page with every figure embedded (``data:image/png;base64``)."""
    directory = Path(directory)
    title = html.escape(manifest.get("title", "psirl report"))
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{title}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{title}</h1>",
    ]
    for block in manifest["blocks"]:
        kind = block["type"]
        if kind == "heading":
            level = min(max(int(block.get("level", 2)), 2), 6)
            parts.append(f"<h{level}>{_inline(block['text'])}</h{level}>")
        elif kind == "text":
            parts.append(f"<p>{_inline(block['text'])}</p>")
        elif kind == "code":
            parts.append(f"<pre>{html.escape(block['text'])}</pre>")
        elif kind == "table":
            parts.append('<div class="table-wrap"><table>')
            if block.get("caption"):
                parts.append(f"<caption>{_inline(block['caption'])}</caption>")
            parts.append("<tr>" + "".join(f"<th>{_inline(c)}</th>" for c in block["columns"]) + "</tr>")
            for row in block["rows"]:
                parts.append("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row) + "</tr>")
            parts.append("</table></div>")
        elif kind == "figure":
            data = base64.b64encode(figure_path(directory, block["path"]).read_bytes()).decode("ascii")
            caption = block.get("caption", "")
            parts.append(
                f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{_inline(caption)}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(directory) -> tuple[Path, Path]:
    """Render ``directory``'s report (see the module docstring) into ``report.md`` and ``report.html``."""
    directory = Path(directory)
    manifest = load_manifest(directory)
    for block in manifest["blocks"]:
        if block["type"] == "figure":
            path = figure_path(directory, block["path"])
            if not path.is_file():
                raise FileNotFoundError(f"report figure {path} does not exist")
            if path.read_bytes()[:8] != b"\x89PNG\r\n\x1a\n":
                raise ValueError(f"report figure {path} is not a PNG file")
    markdown = render_markdown(manifest)
    page = render_html(manifest, directory)
    md = atomic_write(directory / "report.md", lambda tmp: Path(tmp).write_text(markdown))
    page_path = atomic_write(directory / "report.html", lambda tmp: Path(tmp).write_text(page))
    return md, page_path
