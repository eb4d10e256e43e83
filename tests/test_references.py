"""No file of the repository refers to a file that is not in it.

Scanned: Markdown (links, and paths anywhere in the text), the comments and docstrings of
Python files, and TOML comments. A path is checked when it names a folder of this
repository (``docs/design.md``, ``navapp/sim/``) or of the package written from inside it
(``cameras/webcam.py`` for ``navapp/cameras/webcam.py``); a bare Markdown or Python file
name (no folder) must be some file of that name. Everything else (``REC/rig.json``,
``poses.jsonl``, URLs, globs, the script of a ``python NAME.py`` example) names the
user's files, not the repository's: left alone.
"""

from __future__ import annotations

import ast
import io
import re
import subprocess
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXT = r"(?:md|py|toml|cs|js|html|css|sh|txt|cfg|ini|yml|yaml)"
# A path with at least one folder, or a folder ending in "/", not inside a longer word,
# URL or path (the look-behind), not followed by more of a name.
PATH = re.compile(
    rf"(?<![\w/.:\-<>{{}}*$~])((?:\.\./|\./)?(?:[A-Za-z_][\w.-]*/)+(?:[\w.-]+\.{EXT})?)(?![\w/*{{<-])"
)
BARE = re.compile(r"(?<![\w/.:\-*<$])([A-Za-z_][\w-]*\.(?:md|py))(?![\w/*-])")
LINK = re.compile(r"\]\(([^)\s]+)\)")


def tracked_files() -> list[Path]:
    out = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True
    ).stdout.decode()
    return [ROOT / p for p in out.split("\0") if p and (ROOT / p).exists()]


FILES = tracked_files()
NAMES = {p.name for p in FILES}
TOP = {p.relative_to(ROOT).parts[0] for p in FILES if len(p.relative_to(ROOT).parts) > 1}
PACKAGE = {p.name for p in (ROOT / "navapp").iterdir() if p.is_dir() and p.name != "__pycache__"}


def prose(path: Path) -> str:
    """What a file says to people: all of a Markdown file, a Python file's comments and
    docstrings, a TOML file's comments."""
    text = path.read_text(encoding="utf-8", errors="replace")
    if path.suffix == ".md":
        return text
    if path.suffix == ".toml":
        return "\n".join(line.split("#", 1)[1] for line in text.splitlines() if "#" in line)
    parts = [
        tok.string
        for tok in tokenize.generate_tokens(io.StringIO(text).readline)
        if tok.type == tokenize.COMMENT
    ]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                parts.append(doc)
    return "\n".join(parts)


def exists(ref: str, near: Path) -> bool | None:
    """True or False for a path of this repository, None for one that is not ours."""
    ref = ref.split("#", 1)[0]
    first = ref.removeprefix("./").split("/", 1)[0]
    if ref.startswith(("./", "../")):
        return (near.parent / ref).exists()
    if first in TOP:
        return (ROOT / ref).exists()
    if first in PACKAGE:
        return (ROOT / "navapp" / ref).exists()
    return None


def broken_references() -> list[str]:
    bad = []
    for path in FILES:
        if path.suffix not in (".md", ".py", ".toml"):
            continue
        text = prose(path)
        where = path.relative_to(ROOT)
        for target in LINK.findall(text) if path.suffix == ".md" else ():
            if re.match(r"[a-z]+:|#|/", target):
                continue  # a URL, an anchor of the same page, a path of the web app
            if not (path.parent / target.split("#", 1)[0]).exists():
                bad.append(f"{where}: link to {target}")
        for ref in PATH.findall(text):
            if exists(ref, path) is False:
                bad.append(f"{where}: {ref}")
        for m in BARE.finditer(text):
            example = text[max(0, m.start() - 8) : m.start()].endswith(("python ", "python3 "))
            if m.group(1) not in NAMES and not example:
                bad.append(f"{where}: {m.group(1)}")
    return sorted(set(bad))


def test_no_file_refers_to_a_file_that_is_not_in_the_repository() -> None:
    bad = broken_references()
    assert not bad, "references to files that do not exist:\n" + "\n".join(bad)


def test_the_scan_sees_the_references_it_should() -> None:
    """A sample of real references is found and a made-up one is caught."""
    found = set(PATH.findall(prose(ROOT / "README.md")))
    assert {"docs/design.md", "navapp/geometry.py", "navapp/sim/"} <= found
    assert exists("cameras/webcam.py", ROOT / "docs/design.md")
    assert exists("docs/nowhere.md", ROOT / "README.md") is False
    assert exists("REC/rig.json", ROOT / "README.md") is None
