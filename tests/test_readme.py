"""The README's layout section and links match the tree."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def layout_names() -> list[str]:
    block = README.split("## Layout", 1)[1].split("```", 2)[1]
    names = []
    for line in block.splitlines():
        for word in line.split() if line and not line[0].isspace() else []:
            if not (word.endswith("/") or "." in word) or "`" in word:
                break           # the description after the names
            names.append(word)
    return names


def test_the_layout_names_every_folder_of_the_repository_and_nothing_else():
    names = {name.rstrip("/") for name in layout_names()}
    folders = {p.name for p in ROOT.iterdir() if p.is_dir() and not p.name.startswith(".")
               and p.name not in ("build", "dist", "out", "__pycache__")
               and not p.name.endswith(".egg-info")}
    assert folders <= names, f"folders the layout does not name: {sorted(folders - names)}"
    missing = [n for n in names if not (ROOT / n).exists()]
    assert not missing, f"the layout names what is not there: {missing}"


def test_every_link_of_the_readme_leads_to_a_file():
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", README)
    assert links, "the README links to its docs"
    dead = [link for link in links if "://" not in link and not (ROOT / link).is_file()]
    assert not dead, f"links to missing files: {dead}"


def test_the_readme_is_read_in_five_minutes():
    # About 200 words a minute for technical prose.
    assert len(README.split()) <= 1000, len(README.split())
