"""Every file the README and docs/ link to (figures, event files, scripts) is in the repository.

A figure written under an ignored path renders on the machine that made it and is missing from every clone; this
test fails there too, because it asks git whether each linked path would be committed.
"""

import os
import re
import subprocess

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = ["README.md", *sorted(os.path.join("docs", f) for f in os.listdir(os.path.join(REPO, "docs")) if f.endswith(".md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def local_links(doc: str, root: str = REPO) -> list[str]:
    with open(os.path.join(root, doc), encoding="utf-8") as f:
        text = f.read()
    targets = [m.group(1).split("#")[0] for m in LINK.finditer(text)]
    here = os.path.dirname(doc)
    return sorted(
        {os.path.normpath(os.path.join(here, t)) for t in targets if t and "://" not in t and not t.startswith("mailto:")}
    )


def ignored_by_git(paths: list[str]) -> set[str]:
    try:
        out = subprocess.run(["git", "check-ignore", *paths], cwd=REPO, capture_output=True, text=True, check=False)
    except FileNotFoundError:  # no git: existence is all that can be checked
        return set()
    return set(out.stdout.split())


@pytest.mark.parametrize("doc", DOCS)
def test_every_local_link_exists_and_is_not_ignored(doc):
    links = local_links(doc)
    missing = [p for p in links if not os.path.exists(os.path.join(REPO, p))]
    assert not missing, f"{doc} links to files that do not exist: {missing}"
    ignored = ignored_by_git(links) if links else set()
    assert not ignored, f"{doc} links to files that .gitignore keeps out of every clone: {sorted(ignored)}"


def test_the_link_parser_finds_images_and_links_and_drops_anchors_and_urls(tmp_path):
    doc = tmp_path / "docs" / "x.md"
    doc.parent.mkdir()
    doc.write_text("![a](figures/a.png) [b](../README.md#run) [c](https://example.org/x.png) [d](#local)\n")
    assert local_links("docs/x.md", root=str(tmp_path)) == ["README.md", "docs/figures/a.png"]
