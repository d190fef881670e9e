"""The documentation's citations resolve, and LICENSE and CITATION.cff are what they claim.

Checked: every relative link in README.md and docs/ and every `*.md` path cited in README.md, docs/,
test/ and orbital_manipulation/ (code comments, docstrings), setup.py, config/ and urdf/ names a file of
the repository. A path
with a folder resolves from the repository root or from the citing file's folder; a bare name in
a Markdown file from that file's folder, in a Python file from the repository root (so a comment
cites `docs/reference/math.md`, not `math.md`). Each missing citation is printed as file:line.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve()

#: a Markdown link's target: [text](target) or ![alt](target)
LINK = re.compile(r"\]\(([^)\s]+)\)")
LINK_TEXT = re.compile(r"\[[^\]]*\]\(")
#: a cited Markdown file: a path token ending in .md, not inside a longer path or URL
MD_PATH = re.compile(r"(?<![\w./:-])((?:\.\./|\./)?[\w-][\w./-]*\.md)\b")
#: files the code writes (outputs, not citations): a campaign's report, a bag report's summary, a replay's comparison
WRITTEN = {"report.md", "summary.md", "comparison.md"}


def md_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def py_files() -> list[Path]:
    """The code and the files that ship with it (their comments cite docs as the code's do)."""
    files = sorted((ROOT / "test").rglob("*.py")) + sorted((ROOT / "orbital_manipulation").rglob("*.py"))
    files += [ROOT / "setup.py", *sorted((ROOT / "config").glob("*.yaml")), *sorted((ROOT / "urdf").glob("*.urdf"))]
    return [f for f in files if f.resolve() != HERE]


def exists(target: str, citing: Path, bare_from_root: bool) -> bool:
    target = target.split("#", 1)[0]
    if not target:
        return True                                   # an anchor in the same page
    if "/" not in target and bare_from_root:
        return (ROOT / target).exists()
    if (citing.parent / target).exists():
        return True
    # a path with a folder: from the root, or (in the docs) from docs/, as in "notebook/results.md"
    return "/" in target and ((ROOT / target).exists() or (not bare_from_root and (ROOT / "docs" / target).exists()))


def missing_citations() -> list[str]:
    out = []
    for f in md_files() + py_files():
        is_md = f.suffix == ".md"
        for n, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            cited = set()
            if is_md:
                line = LINK_TEXT.sub("](", line)      # a link's text is a label; its target is checked
                cited |= {t for t in LINK.findall(line) if not re.match(r"[a-z][a-z0-9+.-]*:", t)}
            cited |= {t for t in MD_PATH.findall(line) if Path(t).name not in WRITTEN}
            for t in sorted(cited):
                if not exists(t, f, bare_from_root=not is_md):
                    out.append(f"{f.relative_to(ROOT)}:{n}: {t}")
    return out


def test_every_cited_document_exists():
    missing = missing_citations()
    for m in missing:
        print(m)
    assert not missing, f"{len(missing)} citations of files that are not in the repository:\n" + "\n".join(missing)


def test_the_checker_finds_a_missing_citation(tmp_path):
    """The checker itself: a bare name in code resolves from the root, a link from its page."""
    assert exists("README.md", ROOT / "orbital_manipulation" / "x.py", bare_from_root=True)
    assert not exists("math.md", ROOT / "orbital_manipulation" / "x.py", bare_from_root=True)
    assert exists("docs/reference/math.md", ROOT / "test" / "x.py", bare_from_root=True)
    assert exists("../notebook/results.md#x", ROOT / "docs" / "reference" / "x.md", bare_from_root=False)
    assert not exists("CELL.md", ROOT / "test" / "x.py", bare_from_root=True)
    assert exists("notebook/results.md", ROOT / "docs" / "reference" / "x.md", bare_from_root=False)
    assert MD_PATH.findall("see https://example.org/a/README.md and docs/reference/cell.md") == [
        "docs/reference/cell.md"]


def test_license_is_the_apache_license_2_0():
    text = (ROOT / "LICENSE").read_text()
    for phrase in ("Apache License", "Version 2.0, January 2004", "TERMS AND CONDITIONS FOR USE, REPRODUCTION,",
                   "9. Accepting Warranty or Additional Liability.", "END OF TERMS AND CONDITIONS"):
        assert phrase in text
    assert len(text.splitlines()) >= 200


def test_citation_cff_cites_the_software_and_the_paper():
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0"
    assert cff["type"] == "software"
    for key in ("message", "title", "authors", "version", "license"):
        assert cff[key], key
    assert cff["license"] == "Apache-2.0"
    setup = (ROOT / "setup.py").read_text()
    assert f'version="{cff["version"]}"' in setup and 'license="Apache-2.0"' in setup
    paper = cff["preferred-citation"]
    assert paper["type"] == "conference-paper"
    assert paper["title"].startswith("Vitreoretinal Surgical Robotic System with Autonomous Orbital Manipulation")
    assert [a["family-names"] for a in paper["authors"]] == ["Koyama", "Marinho", "Harada"]
    assert all(a["given-names"] for a in paper["authors"])
    assert paper["year"] == 2023
    assert "ICRA" in paper["collection-title"]


@pytest.mark.parametrize("doc", ["docs/reference", "docs/notebook"])
def test_the_docs_are_split_into_reference_and_notebook(doc):
    assert sorted(p.name for p in (ROOT / doc).glob("*.md"))


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_every_anchor_of_a_link_exists():
    missing = []
    for f in md_files():
        for n, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            for t in LINK.findall(line):
                if "#" not in t or re.match(r"[a-z][a-z0-9+.-]*:", t):
                    continue
                path, anchor = t.split("#", 1)
                page = (f.parent / path) if path else f
                if page.suffix != ".md" or not page.exists():
                    continue                       # a missing page is test_every_cited_document_exists's
                anchors = {slug(h) for h in re.findall(r"^#+ (.*)$", page.read_text(encoding="utf-8"), flags=re.M)}
                if anchor not in anchors:
                    missing.append(f"{f.relative_to(ROOT)}:{n}: {t}")
    for m in missing:
        print(m)
    assert not missing, "links to headings that do not exist:\n" + "\n".join(missing)
