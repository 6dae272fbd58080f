"""Citations of the design document (docs/design.md section 1 says how to cite it).

Code, help texts and documents cite ``docs/design.md section N`` or ``section N.M``, several at
once as ``sections 2 and 6``, ``sections 2-3`` or ``sections 2.2, 3 and 5.4``. The checks: every
cited number is a heading of ``docs/design.md`` (``## N. Title`` or ``### N.M Title``); the page
itself refers only to its own sections; and the document is never cited under another name, in
particular not as the upper-case design file of the shared workspace, which is not in the
repository. The checker runs on the real tree and, to show that it can fail, on a small fake one.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from .conftest import REPO

DOC = Path("docs") / "design.md"
#: What is searched for citations, relative to the repository root.
SCANNED = ("python", "tools", "benchmarks", "examples", "tests", "docs", "schemas", "README.md")
SUFFIXES = (".py", ".md", ".usda", ".cfg", ".toml")

#: The workspace's design file, which the repository does not have. Spelt in two pieces so that
#: neither this file nor a tree-wide rename of its citations matches it here.
FOREIGN = "DESIGN" + ".md"

HEADING = re.compile(r"^(?:## (\d+)\. |### (\d+\.\d+) )\S", re.M)
_NUMBER = r"\d+(?:\.\d+)?"
#: One or more section numbers: ``2``, ``2.3``, ``2 and 6``, ``2-3``, ``2.2, 3 and 5.4``. A number
#: after a comma must end the list or be followed by another separator, so that in
#: ``section 3, 2 pi convention`` the list is ``3``.
_NUMBERS = (rf"{_NUMBER}(?:\s*-\s*{_NUMBER}|\s+and\s+{_NUMBER}"
            rf"|\s*,\s*{_NUMBER}(?=\s*(?:,|and\b|[^\w\s]|$)))*")
#: A citation of numbered sections of a file named ``design.md`` in any letter case, with what
#: precedes the name on its line of text (a path, or nothing).
CITATION = re.compile(rf"(\S*?)(design\.md)(?:\s|#)+sections?\s+({_NUMBERS})", re.IGNORECASE)
#: A reference, inside the design page, to one of its own sections (not to the paper's).
INTERNAL = re.compile(rf"(?<!paper )(?<!paper's )\bsections?\s+({_NUMBERS})")


def section_numbers(text: str) -> list[str]:
    """Section numbers of a design page in order: ``"2"`` for ``## 2. ...``, ``"2.3"`` for ``### 2.3 ...``."""
    return [top or sub for top, sub in HEADING.findall(text)]


def cited_numbers(numbers: str) -> list[str]:
    """The section numbers of a citation's list (both ends of a range)."""
    return re.findall(_NUMBER, numbers)


def _line(text: str, position: int) -> int:
    return text.count("\n", 0, position) + 1


def scanned_files(root: Path) -> list[Path]:
    """The text files under ``root`` that may cite the design page."""
    files = []
    for name in SCANNED:
        path = root / name
        if path.is_file():
            files.append(path)
        elif path.is_dir():
            files.extend(p for p in sorted(path.rglob("*")) if p.is_file() and p.suffix in SUFFIXES
                         and "__pycache__" not in p.parts)
    return files


def citations(root: Path) -> list[tuple[str, int, str, list[str]]]:
    """Every citation under ``root``: (file relative to root, line, the name as written, numbers)."""
    found = []
    for path in scanned_files(root):
        text = path.read_text(encoding="utf-8", errors="replace")
        for match in CITATION.finditer(text):
            prefix, name, numbers = match.groups()
            path_part = re.search(r"[\w./-]*$", prefix).group()  # drop brackets, quotes, backticks
            found.append((path.relative_to(root).as_posix(), _line(text, match.start(2)), path_part + name,
                          cited_numbers(numbers)))
    return found


def missing_sections(root: Path, sections: set[str]) -> list[str]:
    """Citations, under any name, of section numbers that are not in ``sections``."""
    return [f"{path}:{line}: cites section {number} ({name}), which {DOC.as_posix()} does not have"
            for path, line, name, numbers in citations(root) for number in numbers if number not in sections]


def misnamed_references(root: Path) -> list[str]:
    """References to the design page under another name than ``docs/design.md``."""
    problems = []
    for path in scanned_files(root):
        text = path.read_text(encoding="utf-8", errors="replace")
        rel = path.relative_to(root).as_posix()
        for match in re.finditer(re.escape(FOREIGN), text):
            problems.append(f"{rel}:{_line(text, match.start())}: names {FOREIGN}, which is not in the "
                            f"repository; cite {DOC.as_posix()} section N")
    for path, line, name, _ in citations(root):
        if name != DOC.as_posix() and name != FOREIGN:
            problems.append(f"{path}:{line}: cites {name!r}; cite {DOC.as_posix()} section N")
    return problems


def internal_missing(text: str, sections: set[str]) -> list[str]:
    """References of the design page to its own sections that do not exist."""
    return [f"{DOC.as_posix()}:{_line(text, match.start())}: refers to section {number}"
            for match in INTERNAL.finditer(text) for number in cited_numbers(match.group(1))
            if number not in sections]


def _design() -> tuple[str, set[str]]:
    text = (REPO / DOC).read_text(encoding="utf-8")
    return text, set(section_numbers(text))


# --------------------------------------------------------------------------- the real tree


def test_design_page_headings_are_numbered_in_order():
    text, _ = _design()
    numbers = section_numbers(text)
    tops = [n for n in numbers if "." not in n]
    assert tops == [str(k) for k in range(1, len(tops) + 1)], tops
    for top in tops:
        subs = [n for n in numbers if n.startswith(f"{top}.")]
        assert subs == [f"{top}.{k}" for k in range(1, len(subs) + 1)], (top, subs)
        if subs:  # subsections follow their own section
            assert numbers.index(subs[0]) == numbers.index(top) + 1
    assert len(numbers) == len(set(numbers))


#: What the code's citations expect each section to hold (words of its heading and text).
CONTENT = {
    "2": ("representation", "least squares", "stencil", "lambda", "error metric"),
    "3": ("albedo", "2 pi", "range", "1e-4", "shape", "running minimum"),
    "4": ("AppProp", "Nystrom", "adjust", "paint", "paste", "filter", "finishing pass"),
    "5": ("irradiance", "Fresnel", "scattering sum", "seven-point", "nearest texel", "camera"),
    "6": ("capture-format.md", "2 rs", "stencil tensor", "s00.R"),
    "7": ("SubEditMaterialAPI", "list op", "variant", "UsdPreviewSurface"),
    "8": ("layer", "subedit.model", "subedit.render", "MODULE LIST"),
    "9": ("paper section",),
    "10": ("pixel", "noise floor"),
}


def _section_text(text: str, number: str) -> str:
    start = re.search(rf"^## {number}\. .*$", text, re.M)
    assert start, f"no section {number}"
    end = re.search(r"^## \d+\. ", text[start.end():], re.M)
    return text[start.start():start.end() + (end.start() if end else len(text))]


@pytest.mark.parametrize("number", sorted(CONTENT, key=int))
def test_cited_sections_hold_what_the_code_expects(number):
    text, _ = _design()
    body = _section_text(text, number).lower()
    missing = [word for word in CONTENT[number] if word.lower() not in body]
    assert not missing, f"section {number} does not mention {missing}"


def test_design_page_refers_only_to_its_own_sections():
    text, sections = _design()
    assert internal_missing(text, sections) == []


def test_every_cited_section_exists():
    """Citations under either name: the design page keeps the numbering the code cites."""
    _, sections = _design()
    assert citations(REPO), "found no citations at all: the scanner is broken"
    assert missing_sections(REPO, sections) == []


def test_the_design_page_is_cited_by_its_path():
    problems = misnamed_references(REPO)
    assert problems == [], "\n".join(problems)


# --------------------------------------------------------------------------- the checker itself


def _fake_tree(root: Path) -> None:
    (root / "docs").mkdir()
    (root / "docs" / "design.md").write_text("# Design\n\n## 1. One\n\n### 1.1 Sub\n\n## 2. Two\n\n"
                                             "See section 1.1 and paper section 7.\n")
    (root / "python" / "pkg").mkdir(parents=True)
    cite = "docs/design.md sec" + "tion"  # pieces, so the real-tree scan does not read these as citations
    (root / "python" / "pkg" / "good.py").write_text(f'"""Math ({cite} 1.1; {cite}s 1 and 2)."""\n')
    (root / "python" / "pkg" / "missing.py").write_text(f'"""Quadrature.\n\nAs in ({cite} 2.4)."""\n')
    (root / "tools").mkdir()
    (root / "tools" / "bare.py").write_text(f"# see {FOREIGN} sec" + "tion 2\n")
    (root / "tools" / "other.py").write_text("# see ../notes/design.md sec" + "tion 1\n")
    (root / "README.md").write_text(f"Conventions: {FOREIGN}, and the (docs/design.md\nsection 9).\n")


def test_checker_reports_missing_and_misnamed_references(tmp_path):
    _fake_tree(tmp_path)
    text = (tmp_path / DOC).read_text()
    sections = set(section_numbers(text))
    assert section_numbers(text) == ["1", "1.1", "2"]
    assert internal_missing(text, sections) == []
    assert internal_missing(text + "Then section 3.2.\n", sections) == [f"{DOC.as_posix()}:10: refers to section 3.2"]

    found = {(path, line, name, tuple(numbers)) for path, line, name, numbers in citations(tmp_path)}
    assert found == {("python/pkg/good.py", 1, "docs/design.md", ("1.1",)),
                     ("python/pkg/good.py", 1, "docs/design.md", ("1", "2")),
                     ("python/pkg/missing.py", 3, "docs/design.md", ("2.4",)),
                     ("tools/bare.py", 1, FOREIGN, ("2",)),
                     ("tools/other.py", 1, "../notes/design.md", ("1",)),
                     ("README.md", 1, "docs/design.md", ("9",))}
    missing = missing_sections(tmp_path, sections)
    assert [m.split(":")[0:2] for m in missing] == [["python/pkg/missing.py", "3"], ["README.md", "1"]]
    misnamed = misnamed_references(tmp_path)
    assert sorted(m.split(":")[0] for m in misnamed) == ["README.md", "tools/bare.py", "tools/other.py"]


def test_citation_lists():
    cite = "docs/design.md sec" + "tion"
    for text, expected in ((f"({cite} 3, 2 pi convention)", ["3"]),
                           (f"({cite}s 2-3, paper section 4.3)", ["2", "3"]),
                           (f"{cite}s 2.2, 3 and 5.4.", ["2.2", "3", "5.4"]),
                           (f"{cite} 5 step 2", ["5"]),
                           (f"{cite} 10.1.", ["10.1"])):
        match = CITATION.search(text)
        assert match and cited_numbers(match.group(3)) == expected, text
