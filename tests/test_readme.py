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
