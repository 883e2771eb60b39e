"""MkDocs hooks for the stewart_jax site (`mkdocs.yml: hooks`).

- `cli.md`'s `<!-- cli-reference -->` marker becomes the reference of `stewart-jax`, generated
  from the argparse parser (`stewart_jax.cli.build_parser`): nothing is typed twice.
- The API reference is checked against `stewart_jax.__all__`: every public name has exactly
  one `::: stewart_jax.NAME` entry and a docstring with a Conventions section that gives its
  frame, units, shape and the paper's equation (or says there is none). Anything missing is
  a warning, which `mkdocs build --strict` turns into a failed build.
- Links to the repository's files (`{repo_url}/blob/main/notebooks/...`, `examples/...`)
  must name files that exist, and every notebook is linked.
"""

from __future__ import annotations

import argparse
import logging
import re
from pathlib import Path

log = logging.getLogger("mkdocs.hooks.stewart_jax")
ROOT = Path(__file__).resolve().parent.parent
CLI_MARKER = "<!-- cli-reference -->"
ENTRY = re.compile(r"^::: stewart_jax\.(\w+)\s*$", re.MULTILINE)

# What a reference entry must say: every public docstring ends with a section
#
#     Conventions:
#         - Frame: ...  ({B}, {P}, {W}, or why there is none)
#         - Units: ...
#         - Shape: ...
#         - Paper: ...  (the equation, section, problem or table, or "not in the paper")
CONVENTIONS = ("Frame", "Units", "Shape", "Paper")
SECTION = re.compile(r"^Conventions:\n((?:[ \t]+.*\n?)+)", re.MULTILINE)


# --- CLI reference ------------------------------------------------------------------------


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _option_rows(parser: argparse.ArgumentParser) -> list[str]:
    formatter = parser._get_formatter()
    rows = ["| option | value | default | description |", "|---|---|---|---|"]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction | argparse._HelpAction):
            continue
        if action.option_strings:
            name = ", ".join(f"`{s}`" for s in action.option_strings)
        else:
            name = f"`{action.dest}`"
        if action.nargs == 0:
            value = ""
        elif action.choices:
            value = " \\| ".join(f"`{c}`" for c in action.choices)
        else:
            metavar = action.metavar or action.dest.upper()
            metavar = " ".join(metavar) if isinstance(metavar, tuple) else metavar
            value = f"`{metavar}`" + (" ..." if action.nargs in ("+", "*") else "")
        if action.required:
            default = "required"
        elif action.default in (None, False, argparse.SUPPRESS) or action.nargs == 0:
            default = ""
        else:
            default = f"`{action.default}`"
        help_text = formatter._expand_help(action) if action.help else ""
        rows.append(f"| {name} | {value} | {default} | {_cell(help_text)} |")
    return rows


def cli_reference() -> str:
    from stewart_jax.cli import build_parser

    parser = build_parser()
    parser.formatter_class = lambda prog: argparse.HelpFormatter(prog, width=80)
    out = [parser.description or "", "", "```text", parser.format_usage().strip(), "```", ""]
    out += _option_rows(parser)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name, p in sub.choices.items():
        p.formatter_class = parser.formatter_class
        out += ["", f"## `stewart-jax {name}`", "", (helps.get(name) or "").capitalize() + ".",
                "", "```text", p.format_usage().strip(), "```", ""]
        out += _option_rows(p)
    return "\n".join(out) + "\n"


def on_page_markdown(markdown: str, page, config, files) -> str:
    if CLI_MARKER in markdown:
        markdown = markdown.replace(CLI_MARKER, cli_reference())
    return markdown


# --- API reference check ------------------------------------------------------------------


def check_api(docs_dir: Path, root: Path = ROOT) -> list[str]:
    """Problems with the API reference, one line each (empty: none): the pages of
    `docs_dir/api` against the package `stewart_jax` found in `root`."""
    import griffe

    package = griffe.load("stewart_jax", search_paths=[str(root)], resolve_aliases=True,
                          try_relative_path=False)
    public = package.members["__all__"].value
    names = [str(n).strip("'\"") for n in getattr(public, "elements", [])]
    if not names:
        return ["stewart_jax.__all__ could not be read statically"]
    entries: dict[str, list[str]] = {}
    for page in sorted((docs_dir / "api").glob("*.md")):
        for name in ENTRY.findall(page.read_text()):
            entries.setdefault(name, []).append(page.name)
    problems = []
    for name in names:
        pages = entries.get(name, [])
        if len(pages) != 1:
            where = ", ".join(pages) if pages else "no page"
            problems.append(f"stewart_jax.{name}: {len(pages)} API entries ({where}), need 1")
        obj = package.members[name]
        obj = obj.final_target if obj.is_alias else obj
        if not obj.docstring or not obj.docstring.value.strip():
            problems.append(f"stewart_jax.{name}: no docstring")
            continue
        section = SECTION.search(obj.docstring.value)
        if section is None:
            problems.append(f"stewart_jax.{name}: the docstring has no Conventions section")
            continue
        missing = [label for label in CONVENTIONS
                   if not re.search(rf"^\s*- {label}: \S", section.group(1), re.MULTILINE)]
        if missing:
            problems.append(f"stewart_jax.{name}: its Conventions section does not say its "
                            + ", ".join(m.lower() for m in missing))
    for name in sorted(set(entries) - set(names)):
        problems.append(f"stewart_jax.{name}: an API entry for a name not in __all__")
    return problems


def check_repo_links(docs_dir: Path, repo_url: str) -> list[str]:
    """Problems with the links to the repository's files (`{repo_url}/blob/main/PATH`, the
    site's `repo_url`): a PATH that is not in this checkout, a notebook no page links."""
    link = re.compile(rf"\]\({re.escape(repo_url.rstrip('/'))}/blob/main/([^)#\s]+)")
    pages = {page: page.read_text() for page in sorted(docs_dir.rglob("*.md"))}
    problems = []
    for page, text in pages.items():
        for target in link.findall(text):
            if not (ROOT / target).exists():
                problems.append(f"{page.relative_to(docs_dir)}: links to {target}, "
                                "which is not in the repository")
    linked = "\n".join(pages.values())
    for notebook in sorted((ROOT / "notebooks").glob("*.ipynb")):
        if f"notebooks/{notebook.name}" not in linked:
            problems.append(f"notebooks/{notebook.name} is not linked from the docs")
    return problems


def on_pre_build(config) -> None:
    docs_dir = Path(config["docs_dir"])
    for problem in check_api(docs_dir) + check_repo_links(docs_dir, config["repo_url"]):
        log.warning(problem)
