r"""``report.html``: ``report.md`` as one self-contained page, its plots and GIFs inline.

The page is ``report.md`` converted by Python-Markdown (tables and all) with every image it
shows embedded as a base64 ``data:`` URI and its style in the page, so it opens from a file, mailed
or copied anywhere, in any browser, with no server and nothing else beside it.

A report is a file people open and pass on, and its text holds values from the command line and the
run directory (the policy's path, ``env_config``, checkpoint names), so the page is built to be safe
whatever those hold: raw HTML in the Markdown is shown as text, never as markup (only the
``<details>``/``<summary>`` lines that fold long commands away are kept, rebuilt without
attributes); Markdown links are shown as text; an image is embedded only when its name is one of the
``files`` the evaluation wrote into the output directory; and the page carries a
Content-Security-Policy (:data:`CSP`) that forbids every script and every fetch, so a browser runs
nothing even if some markup got through. :func:`code_span` and :func:`code_block` quote a value in
Markdown whatever backticks it holds.

Example:
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (out / "dot.gif").write_bytes(bytes.fromhex(
    ...     "47494638396101000100800000000000ffffff21f90401000000002c00000000010001000002024401003b"))
    >>> page = html_report("# Title\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n![dot](dot.gif)\n", out, files=["dot.gif"])
    >>> "<table>" in page, 'src="data:image/gif;base64,R0lGOD' in page
    (True, True)

"""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Collection
from pathlib import Path
from typing import Any

from advgym.common.paths import resolved_inside
from advgym.common.text import escape_control

MEDIA_TYPES = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg",
               ".webp": "image/webp"}  # fmt: skip

CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; base-uri 'none'; form-action 'none'"
"""The page's Content-Security-Policy: no script of any kind, nothing fetched; only inline images and style."""
CSP_META = f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'

STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 72rem; margin: 2rem auto;
       padding: 0 1rem; color: #1b1b1b; line-height: 1.45; }
h1, h2, h3 { line-height: 1.2; }
h2 { border-bottom: 1px solid #ddd; padding-bottom: .2rem; margin-top: 2rem; }
table { border-collapse: collapse; margin: .8rem 0; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #ccc; padding: .25rem .6rem; text-align: left; vertical-align: top; }
td { white-space: nowrap; }
th { background: #f3f3f3; }
tr:nth-child(even) td { background: #fafafa; }
code { background: #f3f3f3; padding: .05rem .25rem; border-radius: 3px; font-size: .85em; white-space: nowrap; }
pre { background: #f6f6f6; padding: .5rem .7rem; border-radius: 4px; overflow-x: auto; }
pre code { background: none; padding: 0; white-space: pre; }
details { margin: .4rem 0 .8rem; }
summary { cursor: pointer; color: #333; }
img { max-width: 100%; height: auto; border: 1px solid #eee; }
"""

_IMG = re.compile(r'<img\b([^>]*?)\bsrc="([^"]*)"([^>]*)>')
_ALT = re.compile(r'\balt="([^"]*)"')
_SUMMARY = re.compile(r"<summary>(.*)</summary>")


def code_span(text: Any) -> str:
    """Return ``text`` as a Markdown code span, shown verbatim whatever backticks it holds (one line).

    Example:
        >>> code_span("a`b")
        '`` a`b ``'

    """
    value = escape_control(text).replace("\n", " ")
    fence = "`" * (1 + max((len(run) for run in re.findall(r"`+", value)), default=0))
    pad = " " if value.startswith("`") or value.endswith("`") or fence != "`" else ""
    return f"{fence}{pad}{value}{pad}{fence}"


def plural(n: int, word: str, many: str | None = None) -> str:
    """Return ``"1 mode"``, ``"2 modes"``: ``n`` and ``word`` in the number ``n`` asks for.

    Example:
        >>> plural(1, "failure"), plural(3, "failure"), plural(2, "x", "x")
        ('1 failure', '3 failures', '2 x')

    """
    return f"{n} {word if n == 1 else (many or word + 's')}"


def code_block(text: Any) -> list[str]:
    """Return ``text`` as the lines of a fenced Markdown code block, shown verbatim whatever it holds."""
    value = escape_control(text)
    fence = "`" * max(3, 1 + max((len(run) for run in re.findall(r"`+", value)), default=0))
    return [fence, *value.split("\n"), fence]


def _markdown() -> Any:
    """A Python-Markdown converter that turns no input into markup: raw HTML and links stay text."""
    import markdown
    from markdown.preprocessors import Preprocessor

    md = markdown.Markdown(extensions=["tables", "fenced_code"], output_format="html")
    md.preprocessors.deregister("html_block")
    for name in ("html", "link", "reference", "short_reference", "image_reference", "short_image_ref", "autolink",
                 "automail"):  # fmt: skip
        md.inlinePatterns.deregister(name)

    class Details(Preprocessor):
        """Keep the lines ``<details>``, ``</details>`` and ``<summary>text</summary>`` (text escaped) as markup."""

        def run(self, lines: list[str]) -> list[str]:
            out = []
            for line in lines:
                summary = _SUMMARY.fullmatch(line.strip())
                if line.strip() in ("<details>", "</details>"):
                    out += ["", self.md.htmlStash.store(line.strip()), ""]
                elif summary:
                    text = html.escape(html.unescape(summary.group(1)))
                    out += ["", self.md.htmlStash.store(f"<summary>{text}</summary>"), ""]
                else:
                    out.append(line)
            return out

    md.preprocessors.register(Details(md), "advgym_details", 20)
    return md


def html_report(
    markdown_text: str, base_dir: Path, title: str = "advgym evaluation", *, files: Collection[str] = ()
) -> str:
    """Return ``markdown_text`` as a self-contained HTML page, embedding the images named in ``files``.

    Args:
        markdown_text: the page's Markdown (``report.md``'s text).
        base_dir: the directory the images are in (the evaluation's ``--out``).
        title: the page's title.
        files: the names, relative to ``base_dir``, of the images the page may embed: the files the
            evaluation wrote. Any other image the Markdown shows is left out, its alt text shown.

    Raises:
        FileNotFoundError: an image in ``files`` is not in ``base_dir``.
        ValueError: an image in ``files`` is not a file type browsers show (:data:`MEDIA_TYPES`).

    """
    body = _markdown().convert(_end_tables(markdown_text))
    root = Path(base_dir).resolve()
    allowed = set(files)

    def inline(match: re.Match[str]) -> str:
        src = html.unescape(match.group(2))
        alt = _ALT.search(match.group(1) + match.group(3))
        if src not in allowed:
            return f"<em>[image not embedded: {alt.group(1) if alt else 'image'}]</em>"
        path = resolved_inside(root, src)
        if path is None:
            raise ValueError(f"cannot inline {src} in report.html: it is outside {root}")
        media_type = MEDIA_TYPES.get(path.suffix.lower())
        if media_type is None:
            raise ValueError(f"cannot inline {path} in report.html: not one of {', '.join(MEDIA_TYPES)}")
        if not path.is_file():
            raise FileNotFoundError(f"report.md shows {src}, which is not in {base_dir}")
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        return f'<img{match.group(1)}src="data:{media_type};base64,{data}"{match.group(3)}>'

    body = _IMG.sub(inline, body)
    return (
        f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n{CSP_META}\n'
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
