"""report.html: self-contained, and in a real browser (headless Chromium) its tables and images render."""

from __future__ import annotations

import base64
import json
import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from advgym.cli import main
from advgym.report.html import CSP_META, STYLE, code_block, code_span, html_report, plural

AGENTS = Path(__file__).resolve().parents[1] / "examples" / "agents"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
# .ci/run installs Chromium and sets this, so that there the browser test fails instead of skipping.
REQUIRE_CHROMIUM = os.environ.get("ADVGYM_REQUIRE_CHROMIUM") == "1"

# Added to a copy of the page: once everything has loaded, what the browser made of each image and table.
PROBE = """<script>
window.addEventListener('load', () => {
  const images = [...document.images].map(i => ({alt: i.alt, complete: i.complete, width: i.naturalWidth,
                                                  height: i.naturalHeight, shown: i.getBoundingClientRect().width}));
  const tables = [...document.querySelectorAll('table')].map(t => ({rows: t.rows.length,
                                                                   height: t.getBoundingClientRect().height}));
  const probe = document.createElement('pre');
  probe.id = 'advgym-probe';
  probe.textContent = JSON.stringify({images, tables});
  document.body.appendChild(probe);
});
</script>"""


def test_the_page_is_self_contained(tmp_path: Path) -> None:
    Image.fromarray(np.full((4, 6, 3), 200, dtype=np.uint8)).save(tmp_path / "plot.png")
    frames = [Image.fromarray(np.full((4, 6, 3), v, dtype=np.uint8)) for v in (0, 255)]
    frames[0].save(tmp_path / "v.gif", save_all=True, append_images=frames[1:], duration=100, loop=0)
    text = "# T\n\n| a | b |\n|---|---|\n| 1 | 2 |\n- a note after the table\n\n![plot](plot.png)\n\n![v](v.gif)\n"
    page = html_report(text, tmp_path, files=["plot.png", "v.gif"])
    sources = re.findall(r'<img\b[^>]*\bsrc="([^"]*)"', page)
    assert [s.split(";")[0] for s in sources] == ["data:image/png", "data:image/gif"]
    assert not re.search(r'(src|href)="(?!data:)', page)  # nothing to fetch: no file, no server, no network
    assert "<script" not in page and "<link" not in page
    assert page.count("<tr>") == 2  # the note after the table is not a row of it, as on GitHub
    with pytest.raises(FileNotFoundError, match=r"missing\.gif"):
        html_report("![x](missing.gif)\n", tmp_path, files=["missing.gif"])


def test_values_stay_verbatim_and_long_commands_fold_away(tmp_path: Path) -> None:
    text = "\n".join([f"- ran {code_span('a`b --no-video')}", "", "<details>", "<summary>replay <b>it</b></summary>",
                      "", *code_block("advgym-replay --x 1,2 `echo`"), "", "</details>", "",
                      "<details open onclick=x>"])  # fmt: skip
    page = html_report(text, tmp_path)
    assert "<code>a`b --no-video</code>" in page  # a backtick in a value does not end its code span
    assert "<details>\n<summary>replay &lt;b&gt;it&lt;/b&gt;</summary>" in page.replace("\n\n", "\n")
    assert "<pre><code>advgym-replay --x 1,2 `echo`\n</code></pre>" in page and "</details>" in page
    assert "&lt;details open onclick=x&gt;" in page  # only the bare lines are kept as markup
    assert re.search(r"\bcode \{[^}]*white-space: nowrap", STYLE)  # `--no-video` never breaks at its hyphen
    assert [plural(1, "mode"), plural(4, "mode"), plural(1, "failure"), plural(0, "failure")] == [
        "1 mode", "4 modes", "1 failure", "0 failures"]  # fmt: skip


# Hostile input (a report is opened and passed on): markup, a backtick that would end a code span, and an
# image of a file outside --out, in the policy's path and in env_config; each script would set the title.
PAYLOAD = "`<script>document.title='ran'</script>` <img src=x onerror=\"document.title='ran'\"> [a](javascript:x)"


@pytest.fixture(scope="module")
def secret(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A PNG outside every --out: the report must not embed it whatever the input points to."""
    path = tmp_path_factory.mktemp("secret") / "secret.png"
    Image.fromarray(np.full((3, 5, 3), 7, dtype=np.uint8)).save(path)
    return path


@pytest.fixture(scope="module")
def cartpole_report(tmp_path_factory: pytest.TempPathFactory, secret: Path) -> Path:
    """A real evaluation of the committed CartPole agent (a copy: the AVF is cached in the run directory).

    Its run directory's path and its ``env_config`` carry :data:`PAYLOAD` and an image of ``secret``.
    """
    run = tmp_path_factory.mktemp("cartpole") / f'run {PAYLOAD} <img src="{secret}"> ![s]({secret})' / "agent"
    shutil.copytree(AGENTS / "cartpole", run, ignore=shutil.ignore_patterns("avf-cache"))
    env_config = {"horizon": 200, "hard_fraction": 0.05, "render_mode": f'{PAYLOAD} <img src="{secret}">'}
    out = run.parent.parent / "out"
    args = ["--policy", str(run / "model.zip"), "--env-config", json.dumps(env_config), "--mode", "search",
            "--episodes", "40", "--workers", "1", "--seed", "0", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    return out


def test_the_report_shows_a_gif_of_each_failure_to_watch(cartpole_report: Path) -> None:
    report = json.loads((cartpole_report / "report.json").read_text())
    videos = report["videos"]["videos"]
    assert videos and all(v["file"] and v["failed_again"] for v in videos)
    assert report["timings"]["video_s"] == report["videos"]["render_s"] > 0
    md = (cartpole_report / "report.md").read_text()
    assert "## Watch it fail" in md
    for v in videos:
        gif = cartpole_report / v["file"]
        assert gif.read_bytes()[:6] == b"GIF89a" and gif.stat().st_size == v["bytes"]
        assert f"]({v['file']})" in md
        assert v["simulation_frames"] == 1 + v["length"]  # CartPole: one frame a step
    page = (cartpole_report / "report.html").read_text()
    assert page.count('src="data:image/gif;base64,') == len(videos)


def test_no_video_skips_the_gifs(cartpole_report: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(cartpole_report, out)  # its episode log: the rerun resumes and runs no episode
    shutil.rmtree(out / "videos")
    command = shlex.split(json.loads((out / "report.json").read_text())["command"])[1:]
    command[command.index("--out") + 1] = str(out)
    assert main([*command, "--no-video"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert "videos" not in report and "video_s" not in report["timings"] and not (out / "videos").exists()
    assert "Watch it fail" not in (out / "report.md").read_text()
    assert (out / "report.html").is_file()


def test_report_html_renders_in_headless_chromium(cartpole_report: Path, tmp_path: Path) -> None:
    if CHROMIUM is None:
        if REQUIRE_CHROMIUM:
            pytest.fail("ADVGYM_REQUIRE_CHROMIUM=1 but no chromium on PATH")
        pytest.skip("no chromium on PATH (Debian: apt-get install chromium)")
    page = tmp_path / "page.html"  # a copy, away from every file the report was made from
    # The probe is a script, which the page's Content-Security-Policy forbids: this copy goes without it.
    text = (cartpole_report / "report.html").read_text()
    assert CSP_META in text
    page.write_text(text.replace(CSP_META, "").replace("</body>", PROBE + "</body>"))
    browser = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
               "--virtual-time-budget=10000", f"--user-data-dir={tmp_path / 'profile'}"]  # fmt: skip
    dom = subprocess.run([*browser, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120,
                         check=True).stdout  # fmt: skip
    found = re.search(r'<pre id="advgym-probe">(.*?)</pre>', dom, re.S)
    assert found, "the page did not finish loading in Chromium"
    probe = json.loads(found.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    report = json.loads((cartpole_report / "report.json").read_text())
    n_videos = len(report["videos"]["videos"])
    assert len(probe["images"]) == len(report["files"]["plots"]) + n_videos
    for image in probe["images"]:  # decoded by the browser, and shown
        assert image["complete"] and image["width"] > 0 and image["height"] > 0 and image["shown"] > 0, image
    assert probe["tables"] and all(t["rows"] >= 2 and t["height"] > 0 for t in probe["tables"])
    # As a person would see it: a screenshot with the page on it, not a blank one.
    shot = tmp_path / "shot.png"
    subprocess.run([*browser, "--window-size=1200,1600", f"--screenshot={shot}", page.as_uri()],
                   capture_output=True, timeout=120, check=True)  # fmt: skip
    pixels = np.asarray(Image.open(shot).convert("L"))
    assert pixels.shape == (1600, 1200) and (pixels < 128).mean() > 0.01


# What Chromium made of each table cell: its text and on how many lines it is laid out.
CELL_PROBE = """<script>
window.addEventListener('load', () => {
  const cells = [...document.querySelectorAll('td')].map(td => {
    const range = document.createRange();
    range.selectNodeContents(td);
    return [td.textContent, new Set([...range.getClientRects()].map(r => Math.round(r.top))).size];
  });
  const probe = document.createElement('pre');
  probe.id = 'advgym-probe';
  probe.textContent = JSON.stringify(cells);
  document.body.appendChild(probe);
});
</script>"""


def test_a_number_in_a_table_never_breaks_across_lines(tmp_path: Path) -> None:
    # In a narrow window, the P_X table's "8.73e-05" broke at its hyphen and read "8.73e-" over "05".
    if CHROMIUM is None:
        if REQUIRE_CHROMIUM:
            pytest.fail("ADVGYM_REQUIRE_CHROMIUM=1 but no chromium on PATH")
        pytest.skip("no chromium on PATH (Debian: apt-get install chromium)")
    header = ["estimator", "component", "share of P_X", "episodes", "failures", "p_c", "95% CI", "share of p",
              "rate p_c/π_c"]  # fmt: skip
    row = ["avf", "hard", "0.0498", "82", "3", "8.73e-05", "[1.53e-05, 0.000884]", "100%", "0.00175 [0.000307, 0.0177]"]
    table = "\n".join("| " + " | ".join(cells) + " |" for cells in (header, ["---"] * len(header), row))
    page = tmp_path / "page.html"
    page.write_text(
        html_report(table + "\n", tmp_path).replace(CSP_META, "").replace("</body>", CELL_PROBE + "</body>")
    )
    browser = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--window-size=480,800",
               "--virtual-time-budget=5000", f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom",
               page.as_uri()]  # fmt: skip
    dom = subprocess.run(browser, capture_output=True, text=True, timeout=120, check=True).stdout
    found = re.search(r'<pre id="advgym-probe">(.*?)</pre>', dom, re.S)
    assert found, "the page did not finish loading in Chromium"
    cells = json.loads(found.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    assert len(cells) == 9 and "8.73e-05" in [text for text, _ in cells]
    assert [text for text, lines in cells if lines != 1] == []


def _dom(page: Path, tmp_path: Path) -> str:
    """The page's DOM after Chromium has loaded it and run whatever it would run."""
    browser = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
               f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom", page.as_uri()]  # fmt: skip
    return subprocess.run(browser, capture_output=True, text=True, timeout=120, check=True).stdout  # type: ignore[list-item]


def test_hostile_input_runs_no_script_and_embeds_no_outside_file(
    cartpole_report: Path, secret: Path, tmp_path: Path
) -> None:
    text = (cartpole_report / "report.html").read_text()
    md = (cartpole_report / "report.md").read_text()
    assert PAYLOAD.split()[0] in md or "document.title" in md  # the hostile values are in the report, as text
    assert CSP_META in text and "script-src" not in text and "default-src 'none'" in text
    assert not re.search(r"<script|<img\b[^>]*\bonerror|<a\b|\bhref=", text, re.I)  # markup shown as text only
    report = json.loads((cartpole_report / "report.json").read_text())
    embedded = report["files"]["plots"] + report["files"]["videos"]
    assert len(re.findall(r"<img\b", text)) == len(embedded)  # only the images the evaluation wrote
    assert base64.b64encode(secret.read_bytes()).decode()[:40] not in text
    if CHROMIUM is None:
        if REQUIRE_CHROMIUM:
            pytest.fail("ADVGYM_REQUIRE_CHROMIUM=1 but no chromium on PATH")
        pytest.skip("no chromium on PATH (Debian: apt-get install chromium): the page was checked, not opened")
    page = tmp_path / "page.html"
    page.write_text(text)
    # Once as written, once without its Content-Security-Policy: the escaping alone keeps every script out.
    # A control page (a script that sets the title) shows that a script that can run, runs.
    control = tmp_path / "control.html"
    control.write_text(text.replace(CSP_META, "").replace("</body>", "<script>document.title='ran'</script></body>"))
    assert "<title>ran</title>" in _dom(control, tmp_path)
    bare = tmp_path / "bare.html"
    bare.write_text(text.replace(CSP_META, ""))
    for candidate in (page, bare):
        dom = _dom(candidate, tmp_path)
        assert "<title>advgym evaluation</title>" in dom, candidate.name
        assert "&lt;script&gt;" in dom  # the payload is there, shown as text
