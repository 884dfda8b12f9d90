r"""``report.html``: ``report.md`` as one self-contained page, its plots and GIFs inline.

The page is ``report.md`` converted by Python-Markdown (tables and all) with every image it
shows embedded as a base64 ``data:`` URI and its style in the page, so it opens from a file, mailed
or copied anywhere, in any browser, with no server and nothing else beside it.

Example:
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (out / "dot.gif").write_bytes(bytes.fromhex(
    ...     "47494638396101000100800000000000ffffff21f90401000000002c00000000010001000002024401003b"))
    >>> page = html_report("# Title\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n![dot](dot.gif)\n", out)
    >>> "<table>" in page, 'src="data:image/gif;base64,R0lGOD' in page
    (True, True)

"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

MEDIA_TYPES = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg",
               ".svg": "image/svg+xml", ".webp": "image/webp"}  # fmt: skip

STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 72rem; margin: 2rem auto;
       padding: 0 1rem; color: #1b1b1b; line-height: 1.45; }
h1, h2, h3 { line-height: 1.2; }
h2 { border-bottom: 1px solid #ddd; padding-bottom: .2rem; margin-top: 2rem; }
table { border-collapse: collapse; margin: .8rem 0; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #ccc; padding: .25rem .6rem; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
tr:nth-child(even) td { background: #fafafa; }
code { background: #f3f3f3; padding: .05rem .25rem; border-radius: 3px; font-size: .85em;
       overflow-wrap: anywhere; }
img { max-width: 100%; height: auto; border: 1px solid #eee; }
"""

_IMG_SRC = re.compile(r'(<img\b[^>]*?\bsrc=")([^"]+)(")')


def html_report(markdown_text: str, base_dir: Path, title: str = "advgym evaluation") -> str:
    """Return ``markdown_text`` as a self-contained HTML page; images are read from paths relative to ``base_dir``.

    Raises:
        FileNotFoundError: an image the Markdown shows is not in ``base_dir``.
        ValueError: an image is not a file type browsers show (:data:`MEDIA_TYPES`).

    """
    import markdown

    body = markdown.markdown(_end_tables(markdown_text), extensions=["tables", "fenced_code"], output_format="html")

    def inline(match: re.Match[str]) -> str:
        src = html.unescape(match.group(2))
        if src.startswith("data:"):
            return match.group(0)
        path = base_dir / src
        media_type = MEDIA_TYPES.get(path.suffix.lower())
        if media_type is None:
            raise ValueError(f"cannot inline {path} in report.html: not one of {', '.join(MEDIA_TYPES)}")
        if not path.is_file():
            raise FileNotFoundError(f"report.md shows {src}, which is not in {base_dir}")
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        return f"{match.group(1)}data:{media_type};base64,{data}{match.group(3)}"

    body = _IMG_SRC.sub(inline, body)
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>{html.escape(title)}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n{body}\n</body>\n</html>\n"
    )


def _end_tables(text: str) -> str:
    """End each table at its last row, as GitHub does: Python-Markdown takes the lines after it (a list) as rows."""
    lines = text.split("\n")
    out: list[str] = []
    for previous, line in zip(["", *lines], lines, strict=False):
        if previous.lstrip().startswith("|") and line.strip() and not line.lstrip().startswith("|"):
            out.append("")
        out.append(line)
    return "\n".join(out)


def write_html_report(out_dir: Path, markdown_text: str, name: str = "report.html") -> Path:
    """Write :func:`html_report` of ``markdown_text`` (``report.md``'s text) to ``out_dir/name``; returns the path."""
    path = Path(out_dir) / name
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(html_report(markdown_text, Path(out_dir)), encoding="utf-8")
    tmp.replace(path)
    return path
