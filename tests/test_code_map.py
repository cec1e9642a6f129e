"""README.md's "Map of the code" names every module and sub-folder of edgs/, and nothing that is not there.

The map is the ``` block under "## Map of the code": a line that starts with `edgs/FOLDER/` (or `edgs/` for
the top level) opens that folder's entry, indented lines continue it. In an entry, `name.py` names a module
of the folder and `name/` a sub-folder (whose own modules the entry may describe in words).
"""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "edgs"

MODULE = re.compile(r"(?<![\w/.])([A-Za-z_]\w*\.py)\b")
SUBFOLDER = re.compile(r"(?<![\w/.])([A-Za-z_]\w*)/(?=[\s,)]|$)")
ENTRY = re.compile(r"^(edgs/(?:\w+/)?)(\s|$)")


def code_map_entries(readme: str) -> dict[str, str]:
    """Folder ("edgs/", "edgs/scene/", ...) -> the text of its entry in the map."""
    section = readme.split("## Map of the code", 1)[1]
    block = section.split("```", 2)[1]
    entries: dict[str, str] = {}
    folder = None
    for line in block.splitlines():
        opened = ENTRY.match(line)
        if opened:
            folder = opened.group(1)
            entries[folder] = entries.get(folder, "") + " " + line[len(folder):]
        elif line.startswith(" ") and folder is not None:
            entries[folder] += " " + line
        else:
            folder = None  # tests/, docs/ ...: not the package
    return entries


def named_in(text: str) -> set[str]:
    return set(MODULE.findall(text)) | {f"{name}/" for name in SUBFOLDER.findall(text)}


def present_in(folder: Path) -> set[str]:
    """Modules (except __init__.py) and sub-folders with files (except __pycache__) of `folder`."""
    names = {p.name for p in folder.glob("*.py") if p.name != "__init__.py"}
    names |= {f"{p.name}/" for p in folder.iterdir() if p.is_dir() and p.name != "__pycache__"
              and any(q.is_file() for q in p.rglob("*") if "__pycache__" not in q.parts)}
    return names


def package_folders() -> list[Path]:
    """edgs/ and its direct sub-packages: the folders with an entry of their own."""
    return [PACKAGE] + sorted(p for p in PACKAGE.iterdir() if (p / "__init__.py").is_file())


def test_the_code_map_matches_the_tree():
    entries = code_map_entries((ROOT / "README.md").read_text())
    problems = []
    folders = package_folders()
    for folder in folders:
        key = folder.relative_to(ROOT).as_posix() + "/"
        if key not in entries:
            problems.append(f"{key}: no entry in the map")
            continue
        own_entries = {f"{p.name}/" for p in folders if p.parent == folder}  # edgs/scene/ ... under edgs/
        named, present = named_in(entries[key]), present_in(folder) - own_entries
        problems += [f"{key}{name}: in the tree, not in the map" for name in sorted(present - named)]
        problems += [f"{key}{name}: in the map, not in the tree" for name in sorted(named - present)]
    problems += [f"{key}: in the map, not a package folder" for key in sorted(entries)
                 if not (ROOT / key / "__init__.py").is_file()]
    assert not problems, "README.md's Map of the code is out of date:\n  " + "\n  ".join(problems)


def test_the_map_parser_reads_entries_modules_and_subfolders():
    readme = ("## Map of the code\n\n```\nedgs/x/   a.py (the A), b.py, sub/ (c, d)\n"
              "          e.py (docs/f.md, `edgs x / y`)\nedgs/     g.py\ntests/  h.py\n```\n## Next\n")
    entries = code_map_entries(readme)
    assert sorted(entries) == ["edgs/", "edgs/x/"]
    assert named_in(entries["edgs/x/"]) == {"a.py", "b.py", "sub/", "e.py"}
    assert named_in(entries["edgs/"]) == {"g.py"}
