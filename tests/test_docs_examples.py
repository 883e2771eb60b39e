"""Every documented example runs (issue 28): each fenced `python` block and each `bash`
block that calls `stewart-jax`, of README.md and docs/**/*.md, run in order, page by page,
in a temporary directory (also `$HOME`) as a new user would paste them.

- Python blocks of a page share one namespace, in this process; bash blocks run in `bash -e`
  with this environment's `stewart-jax` first on `PATH`.
- The install steps (`python3 -m venv`, `. .venv/bin/activate`, `pip install`) are what this
  suite runs in; a block repeated verbatim on several pages runs once.
- A long example names its small size in the block: a comment `# small run: --trials 8` (or
  `trials=8` in Python) sets those flags (keywords) for the run here.
- A printed number the block states is checked: a `print(...)  # about 4e-5 m` prints a
  number within 2x of it, and a comment that starts with a value (`# (8, 6, 3) (8, 6, 7)`,
  `# [] and ...`) is the start of what is printed.
"""

import builtins
import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import child_xla_flags

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").rglob("*.md"))
FENCE = re.compile(r"^```(\w+)[^\n]*\n(.*?)^```", re.M | re.S)
SMALL = re.compile(r"#.*?small run: ([^(#\n]*)")
INSTALL = ("python3 -m venv", ". .venv/bin/activate", "pip install")


@dataclasses.dataclass(frozen=True)
class Block:
    page: str
    line: int
    lang: str
    code: str


def blocks(page: Path) -> list[Block]:
    text = page.read_text()
    out = []
    for m in FENCE.finditer(text):
        lang, code = m.group(1), m.group(2)
        if lang == "python" or (lang == "bash" and "stewart-jax" in code):
            line = text.count("\n", 0, m.start()) + 1
            out.append(Block(str(page.relative_to(ROOT)), line, lang, code))
    return out


def _all_blocks():
    seen, pages = set(), {}
    for page in PAGES:
        for b in blocks(page):
            key = (b.lang, b.code)
            if b.lang == "bash" and key in seen:
                continue  # the same command on several pages runs once
            seen.add(key)
            pages.setdefault(b.page, []).append(b)
    return pages


BLOCKS = _all_blocks()


def _spec(spec: str, lang: str) -> list[tuple[str, str]]:
    """`[(keyword or flag, value)]` of a `# small run:` comment."""
    if lang == "python":
        return [tuple(kv.strip().split("=", 1)) for kv in spec.split(",") if kv.strip()]
    out = []
    for token in spec.split():
        if token.startswith("--"):
            out.append((token, ""))
        else:
            out[-1] = (out[-1][0], f"{out[-1][1]} {token}".strip())
    return out


def small_run(code: str, lang: str) -> str:
    """`code` with its `# small run:` keywords (Python) or flags (bash) set: a value given
    in the block is replaced, a missing one added to the commented line's call."""
    lines = code.split("\n")
    for i in range(len(lines)):
        m = SMALL.search(lines[i])
        if not m:
            continue
        comment = lines[i][lines[i].index("#") :]  # kept out of the search, put back
        lines[i] = lines[i][: lines[i].index("#")] + "\0"
        missing, text = [], "\n".join(lines)
        for name, value in _spec(m.group(1).strip().rstrip(";,. "), lang):
            if lang == "python":
                pattern, new = rf"\b{name}=[^,)\n]+", f"{name}={value}"
            else:
                pattern, new = rf"{name}(?=\s|$)(?: (?!-)[^\s\\#]+)*", f"{name} {value}".strip()
            if re.search(pattern, text):
                text = re.sub(pattern, new, text, count=1)
            else:
                missing.append(new)
        lines = text.split("\n")
        lines[i] = lines[i].replace("\0", comment)
        if missing:
            line = lines[i]
            body = line[: line.index("#")].rstrip()
            rest = line[len(body) :]
            if lang == "python":
                cut = body.rindex(")")
                body = body[:cut] + ", " + ", ".join(missing) + body[cut:]
            else:
                body = " ".join([body, *missing])
            lines[i] = body + rest
    return "\n".join(lines)


def without_install(code: str) -> str:
    """The block less the install steps this suite already ran."""
    lines = []
    for line in code.splitlines():
        parts = [p for p in line.split("&&") if not p.strip().startswith(INSTALL)]
        if parts:
            lines.append("&&".join(parts).strip())
    return "\n".join(lines) + "\n"


STATED = re.compile(r"print\(.*\)\s+#\s*(.*)$")


def _stated(comment: str):
    """What a comment says a print shows: ("about", x), ("starts", text) or None."""
    m = re.match(r"about (-?[\d.]+(?:e[-+]?\d+)?)", comment)
    if m:
        return "about", float(m.group(1))
    m = re.match(r"((?:[\[(][^\])]*[\])]\s*)+)", comment)
    if m:
        return "starts", m.group(1).strip()
    return None


def run_python(block: Block, namespace: dict) -> None:
    code = small_run(block.code, "python")
    claims = {}
    for k, line in enumerate(code.splitlines(), 1):
        m = STATED.search(line)
        if m and _stated(m.group(1)):
            claims[k] = _stated(m.group(1))
    printed = {}

    def recording_print(*args, **kw):
        frame = sys._getframe(1)
        if frame.f_code.co_filename == block.page:
            printed[frame.f_lineno] = args
        builtins.print(*args, **kw)

    namespace["print"] = recording_print
    exec(compile(code, block.page, "exec"), namespace)  # noqa: S102
    for k, (kind, value) in claims.items():
        assert k in printed, f"{block.page}:{block.line + k}: the print did not run"
        args = printed[k]
        if kind == "about":
            shown = float(args[-1])
            assert value / 2 <= shown <= value * 2, (
                f"{block.page}:{block.line + k}: printed {shown:g}, the page says about "
                f"{value:g}")  # fmt: skip
        else:
            text = " ".join(str(a) for a in args)
            assert text.startswith(value), (
                f"{block.page}:{block.line + k}: printed {text[:80]!r}, the page says {value!r}")


def run_bash(block: Block, directory: Path) -> None:
    script = without_install(small_run(block.code, "bash"))
    env = dict(os.environ, HOME=str(directory), XLA_FLAGS=child_xla_flags(),
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")  # fmt: skip
    run = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", script], cwd=directory,
                         env=env, capture_output=True, text=True, timeout=900)  # fmt: skip
    assert run.returncode == 0, (
        f"{block.page}:{block.line}: exit {run.returncode}\n{script}\n{run.stderr[-3000:]}")
    assert "Traceback" not in run.stderr, run.stderr[-3000:]


def test_the_examples_are_found_and_named_small():
    """The blocks this test runs: every page's, the long ones with their small size."""
    pages = set(BLOCKS)
    assert {"README.md", "docs/getting-started.md", "docs/guides/controller.md",
            "docs/guides/design.md", "docs/guides/reports.md",
            "docs/guides/studies.md"} <= pages  # fmt: skip
    code = "\n".join(b.code for bs in BLOCKS.values() for b in bs)
    for long in ("stewart-jax reproduce", "trials=1000", "--trials 10000", "sj.design("):
        lines = [s for s in code.splitlines() if long in s]
        assert lines, long
    assert small_run("x = f(a=1,\n      b=2)  # small run: a=3, c=4\n", "python") == (
        "x = f(a=3,\n      b=2, c=4)  # small run: a=3, c=4\n")
    assert small_run("stewart-jax study --trials 100 --seed 1  # small run: --trials 8 --quick"
                     "\n", "bash") == ("stewart-jax study --trials 8 --seed 1 --quick  # small "
                                       "run: --trials 8 --quick\n")  # fmt: skip
    installed = without_install("python3 -m venv .venv && . .venv/bin/activate && pip install "
                                ". && stewart-jax reproduce --quick\n")  # fmt: skip
    assert installed == "stewart-jax reproduce --quick\n"


@pytest.mark.slow
@pytest.mark.parametrize("page", sorted(BLOCKS), ids=str)
def test_documented_examples_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path))
    namespace = {"__name__": "__docs__"}
    for block in BLOCKS[page]:
        if block.lang == "python":
            run_python(block, namespace)
        else:
            run_bash(block, tmp_path)
