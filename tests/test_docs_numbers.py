"""The numbers that README.md and docs/*.md quote are those of the files they name.

A page marks where its numbers come from with a line that starts ``Source:`` (or ``Sources:``) and names, in
backticks, files under ``benchmarks/results/<machine>/`` or ``tests/``. Such a line covers the text from the heading
or the ``Source:`` line before it down to itself, and for a results file it names the CPU in words. Within that text:

* every number outside code (a decimal, an integer, ``1.4e-05``) equals, at the precision quoted, a number of one of
  its files: ``1,189`` stands for 1189.10, ``0.83×`` for 0.83x, ``≥ 0.95`` for a test's bound of 0.95;
* a fenced ``text`` block is output, copied: its lines appear in one of its files as they are. The README's demo
  table is that of its ``demo.txt`` exactly, each run's last epoch: the lines from the first that starts ``run `` to the
  last before ``curves:`` (the file is ``python train.py``'s output, as ``benchmarks/record.py demo -- python train.py``
  records it, or that table alone under the same ``#`` header).

Outside such text no measured number may appear: no decimal, no number with a unit of time, rate, size, share or
ratio (``12 s``, ``3%``, ``2×``, ``19 frames/s``); settings (``8 × 400 frames``, ``T = 16``) and commands stay free.
Lines are at most 120 characters (copied output excepted); the README is the front door, at most 200 lines.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
MAX_LINE = 120

NUMBER = re.compile(r"(?<![\w.])(\d+(?:,\d{3})*(?:\.\d+)?(?:e[-+]?\d+)?)(?![\w])", re.I)
FILE_NUMBER = re.compile(r"\d+(?:,\d{3})*(?:\.\d+)?(?:e[-+]?\d+)?", re.I)
UNIT = r"(?:%|×(?!\s?\d)|ms|s|min|h|GFLOP(?:/s)?|frames/s|steps/s|windows/s|samples/s|KB|MB|GB|GHz|days?)"
MEASURED = re.compile(rf"(?<![\w.])\d+(?:,\d{{3}})*(?:\.\d+|e[-+]?\d+)|(?<![\w.])\d+(?:,\d{{3}})*\s?{UNIT}(?![\w/])",
                      re.I)
SOURCE = re.compile(r"^Sources?:")
CPU_WORDS = {"xeon": "Xeon", "epyc": "EPYC"}


def _fences(lines: list[str]):
    """(start, end, info) of every fenced block: lines start..end inclusive of the fences."""
    out, i = [], 0
    while i < len(lines):
        m = re.match(r"^```(\S*)", lines[i])
        if m:
            j = next(k for k in range(i + 1, len(lines)) if lines[k].startswith("```"))
            out.append((i, j, m.group(1)))
            i = j
        i += 1
    return out


def _prose(line: str) -> str:
    """A line without its code spans and link targets (commands, paths, addresses are not quoted numbers)."""
    line = re.sub(r"`[^`]*`", " ", line)
    return re.sub(r"\]\([^)]*\)", "]", line)


def _value(token: str) -> tuple[float, float]:
    """A quoted number and half a unit of its last digit."""
    t = token.replace(",", "")
    mant, _, exp = t.lower().partition("e")
    decimals = len(mant.partition(".")[2])
    return float(t), 0.5 * 10.0 ** (int(exp or 0) - decimals)


def _file_numbers(path: Path) -> list[float]:
    return [float(t.replace(",", "")) for t in FILE_NUMBER.findall(path.read_text())]


def demo_table(text: str) -> str:
    """The demo's printed tables (offline, then online) from its output or a results file of it, each run's
    last epoch only (the table prints every epoch of every run)."""
    lines = text.splitlines()
    start = next(i for i, x in enumerate(lines) if x.startswith("run "))
    end = next((i for i in range(start, len(lines)) if lines[i].startswith(("curves:", "comparison:"))), len(lines))
    rows = lines[start:end]
    first_baseline = next((i for i, x in enumerate(rows) if x.startswith("baseline: ")), len(rows))
    epochs = rows[1:first_baseline]  # "<run> <epoch> ..." per run and epoch
    last = {x.split()[0]: x for x in epochs if x.split()}
    return "\n".join([rows[0], *(x for x in epochs if last.get(x.split()[0] if x.split() else None) == x),
                      *rows[first_baseline:]]).strip("\n")


class Page:
    def __init__(self, path: Path):
        self.path, self.name = path, path.relative_to(ROOT).as_posix()
        self.lines = path.read_text().splitlines()
        self.fences = _fences(self.lines)
        self.scopes = []  # (first line, Source line, [files])
        self.source_text = {}  # Source paragraph's last line -> its text
        first, i = 0, 0
        while i < len(self.lines):
            line = self.lines[i]
            if self._in_fence(i) is None and line.startswith("#"):
                first = i + 1
            elif self._in_fence(i) is None and SOURCE.match(line):
                end = i
                while end + 1 < len(self.lines) and self.lines[end + 1].strip():
                    end += 1  # the Source paragraph goes on to the next blank line
                text = " ".join(self.lines[i:end + 1])
                files = [ROOT / p for p in re.findall(r"`([^`\s]+)`", text)]
                self.scopes.append((first, end, files))
                self.source_text[end] = text
                first = i = end + 1
                continue
            i += 1

    def _in_fence(self, i: int):
        return next((f for f in self.fences if f[0] <= i <= f[1]), None)

    def scope_of(self, i: int):
        return next((s for s in self.scopes if s[0] <= i <= s[1]), None)


@pytest.fixture(scope="module", params=PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def page(request) -> Page:
    return Page(request.param)


def test_sources_exist_and_name_their_cpu(page):
    for _, i, files in page.scopes:
        assert files, f"{page.name}:{i + 1}: a Source line names no file in backticks"
        for f in files:
            rel = f.relative_to(ROOT).as_posix()
            assert rel.startswith(("benchmarks/results/", "tests/")), f"{page.name}:{i + 1}: {rel}: not a results file or a test"
            assert f.is_file(), f"{page.name}:{i + 1}: {rel} does not exist"
            if rel.startswith("benchmarks/results/"):
                machine = rel.split("/")[2]
                word = next((w for k, w in CPU_WORDS.items() if machine.startswith(k)), machine.split("-")[0])
                assert word.lower() in _prose(page.source_text[i]).lower(), \
                    f"{page.name}:{i + 1}: the Source line of {rel} does not name its CPU ({word}) in words"


def test_quoted_numbers_equal_their_files(page):
    numbers = {}
    bad = []
    for first, last, files in page.scopes:
        pool = [n for f in files for n in numbers.setdefault(f, _file_numbers(f))]
        for i in range(first, last + 1):
            if page._in_fence(i) is not None:
                continue
            for token in NUMBER.findall(_prose(page.lines[i])):
                v, half = _value(token)
                if not any(abs(abs(v) - abs(n)) <= half * (1 + 1e-9) for n in pool):
                    bad.append(f"{page.name}:{i + 1}: {token} is in none of {[f.name for f in files]}")
    assert not bad, "\n".join(bad)


def test_no_number_without_a_source(page):
    bad = []
    for i, line in enumerate(page.lines):
        fence = page._in_fence(i)
        if page.scope_of(i) is not None and (fence is None or fence[2] == "text"):
            continue
        if fence is not None and fence[2] not in ("", "text"):
            continue  # commands and code
        if fence is not None and fence[2] == "text":
            bad.append(f"{page.name}:{i + 1}: output (a text block) outside a Source line's text")
            continue
        for m in MEASURED.finditer(_prose(line) if fence is None else line):
            bad.append(f"{page.name}:{i + 1}: {m.group(0)!r} is quoted without a Source line")
    assert not bad, "\n".join(bad)


def test_copied_output_is_in_its_files(page):
    for start, end, info in page.fences:
        if info != "text":
            continue
        scope = page.scope_of(start)
        assert scope is not None, f"{page.name}:{start + 1}: a text block outside a Source line's text"
        text = "\n".join(f.read_text() for f in scope[2])
        block = page.lines[start + 1:end]
        if any(f.name == "demo.txt" for f in scope[2]):
            (demo,) = [f for f in scope[2] if f.name == "demo.txt"]
            assert "\n".join(block) == demo_table(demo.read_text()), \
                f"{page.name}:{start + 1}: the demo's table differs from {demo.relative_to(ROOT)}"
        else:
            lines = text.splitlines()
            missing = [x for x in block if x.strip() and x not in lines]
            assert not missing, f"{page.name}:{start + 1}: lines not in {[f.name for f in scope[2]]}: {missing[:3]}"


def test_line_lengths(page):
    long = [f"{page.name}:{i + 1}: {len(x)} characters" for i, x in enumerate(page.lines)
            if len(x) > MAX_LINE and not ((f := page._in_fence(i)) is not None and f[2] == "text")]
    assert not long, "\n".join(long)


def test_readme_is_the_front_door():
    readme = Page(ROOT / "README.md")
    assert len(readme.lines) <= 200, len(readme.lines)
    demo = [s for s in readme.scopes if any(f.name == "demo.txt" for f in s[2])]
    assert demo and any(info == "text" and demo[0][0] <= a <= demo[0][1] for a, _, info in readme.fences), \
        "the README shows the demo's table from its demo.txt"
    for target in re.findall(r"\]\((docs/[^)#]+)", "\n".join(readme.lines)):
        assert (ROOT / target).is_file(), f"README links to {target}, which does not exist"


def test_readme_commands_are_ci():
    """.ci/run runs what the README's first block says: install, then lint and test."""
    readme = (ROOT / "README.md").read_text()
    first = re.search(r"```bash\n(.*?)```", readme, re.S).group(1)
    commands = [c.split("#")[0].strip() for c in first.splitlines()]
    ci = [c.strip() for c in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert commands[0] == 'pip install -e ".[test]" torch==2.13.0' and commands[0] in ci
    assert commands[1] == "python train.py"
    lint, test = (c.strip() for c in commands[2].split("&&"))
    assert lint in ci and test in ci


def test_checker_catches_a_wrong_number(tmp_path):
    """A number that is not its file's, and one quoted without a source, are both found."""
    src = ROOT / "benchmarks" / "results" / "epyc-avx2-no-bf16-2vcpu" / "bench_vpt.txt"
    assert _value("1,189") == (1189.0, 0.5) and _value("1.4e-05")[1] == pytest.approx(5e-7)
    pool = _file_numbers(src)
    assert any(abs(n - 16.37) < 1e-9 for n in pool) and not any(abs(n - 16.39) <= 0.005 for n in pool)
    assert MEASURED.search("took 12 s") and MEASURED.search("0.83× faster") and MEASURED.search("3%")
    assert not MEASURED.search("8 × 400 frames, T = 16, SigLIP2-B/16, 640×360")
