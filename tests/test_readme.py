"""The README's headline rows are the committed comparison's (docs/results/compare_four_mode_linear/
comparison.md, written by `optocool compare four_mode_linear`): the best model-based controller
named there with its energy, and the verdict of each learned row against it."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COMPARE = ROOT / "docs" / "results" / "compare_four_mode_linear" / "comparison.md"


def _committed():
    md = COMPARE.read_text()
    full = re.findall(r"Best baseline seeing the (observation|full state): \*\*(.+?)\*\*, (.+?) quanta\.", md)
    verdicts = re.findall(r"\*\*learned: (\S+) .*?\*\* against .*?: \*\*(win|tie|loss)\*\*", md)
    return full, verdicts


def test_readme_names_the_best_baseline_of_the_committed_comparison():
    readme = (ROOT / "README.md").read_text()
    full, _ = _committed()
    assert {info for info, _, _ in full} == {"observation", "full state"}
    for info, name, energy in full:
        rows = [line for line in readme.splitlines() if name in line]
        assert rows, f"README has no row for the best {info} baseline {name!r}"
        assert any(energy in line for line in rows), f"README's row for {name!r} does not give {energy}"


def test_readme_states_the_verdicts_of_the_committed_comparison():
    readme = (ROOT / "README.md").read_text()
    _, verdicts = _committed()
    assert verdicts
    for entry, v in verdicts:
        rows = [line for line in readme.splitlines() if entry in line]
        assert any(f"**{v}**" in line for line in rows), f"README does not say {v} for {entry}"


#: copies of a run folder's report.md: their figures/ links are the run folder's
RUN_REPORTS = ("*_report.md",)


def _links(path: Path):
    """(text, target) of every Markdown link and image outside code blocks."""
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    for m in re.finditer(r"(!?)\[([^\]]*)\]\(([^)\s]*)[^)]*\)", text):
        yield m.group(1) + m.group(2), m.group(3)


def test_every_link_of_the_docs_has_a_text_and_a_target_that_exists():
    """issue 31.9: docs/results/README.md had empty links ("see  for", "[]()") and, moved from the
    top folder, targets relative to it (docs/theory.md from docs/results/)."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    pages = [p for p in pages if not any(p.match(g) for g in RUN_REPORTS)]
    bad = []
    for page in pages:
        if re.search(r"\(see  for|\[\]\(\)", page.read_text()):
            bad.append(f"{page.relative_to(ROOT)}: an empty link")
        for text, target in _links(page):
            if not target or text in ("", "!"):
                bad.append(f"{page.relative_to(ROOT)}: [{text}]({target})")
            elif not re.match(r"[a-z][a-z0-9+.-]*:|#", target):
                if not (page.parent / target.split("#")[0]).exists():
                    bad.append(f"{page.relative_to(ROOT)}: {target} does not exist")
    assert not bad, bad


def test_the_documented_fmu_file_names_are_the_builds():
    """issue 31.9: a membrane FMU is MembraneCavity_membrane_n16_b1.fmu, which the documented
    pattern MembraneCavity_<preset>_b<B>.fmu did not say."""
    from optocool_plant.build import fmu_path

    assert fmu_path("four_mode_linear", 80).name == "MembraneCavity_four_mode_linear_b80.fmu"
    assert fmu_path("membrane", 1, modes=16).name == "MembraneCavity_membrane_n16_b1.fmu"
    for doc in ("native_fmi.md", "using_the_fmu.md"):
        text = " ".join((ROOT / "docs" / doc).read_text().split())
        assert "`MembraneCavity_<preset>_b<B>.fmu`" in text and "`_n<N>` before `_b<B>`" in text, doc
        assert "`MembraneCavity_membrane_n16_b1.fmu`" in text, doc
