"""requirements.lock (what `make run`, `make test` and CI install) pins every dependency of pyproject's
base and the extras dev + sweep (sb3 through dev), transitive ones included, at versions inside
pyproject's ranges, each with its hashes; the Makefile installs from it alone."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"


def _pins() -> dict[str, tuple[Version, int]]:
    """{name: (version, number of hashes)} of the lock's requirement lines."""
    out = {}
    for block in re.split(r"\n(?=\S)", LOCK.read_text()):
        m = re.match(r"([A-Za-z0-9_.-]+)==(\S+)", block)
        if m:
            out[canonicalize_name(m[1])] = (Version(m[2]), len(re.findall(r"--hash=sha256:[0-9a-f]{64}", block)))
    return out


def _wanted(extras=("dev", "sweep")) -> list[Requirement]:
    """pyproject's requirements of the base and ``extras``, the self-references (optocool[sb3]) expanded."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    todo, seen, out = list(extras), set(), [Requirement(r) for r in project["dependencies"]]
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        for r in map(Requirement, project["optional-dependencies"][extra]):
            if canonicalize_name(r.name) == "optocool":
                todo += sorted(r.extras)
            else:
                out.append(r)
    return out


def test_the_lock_pins_every_dependency_within_pyprojects_ranges_with_hashes():
    pins = _pins()
    wanted = _wanted()
    assert len(wanted) > 15 and "sb3-contrib" in {canonicalize_name(r.name) for r in wanted}
    for r in wanted:
        name = canonicalize_name(r.name)
        assert name in pins, f"{r} is not in requirements.lock: regenerate it (pip-compile pyproject.toml)"
        version, hashes = pins[name]
        assert r.specifier.contains(version, prereleases=True), f"requirements.lock pins {name} {version}, outside {r}"
    assert all(h for _, h in pins.values()), [n for n, (_, h) in pins.items() if not h]
    assert "setuptools" in pins  # the project's own build runs without isolation, from the lock's setuptools


def test_the_makefile_installs_from_the_lock_alone():
    make = (ROOT / "Makefile").read_text()
    stamp = make[make.index("$(STAMP):") :].split("\n\n")[0]
    assert "requirements.lock" in stamp.splitlines()[0]  # the stamp is remade when the lock changes
    installs = [line.strip() for line in stamp.splitlines() if "pip install" in line]
    assert installs == [
        "$(VENV)/bin/pip install --quiet --require-hashes -r requirements.lock",
        "$(VENV)/bin/pip install --quiet --no-deps --no-build-isolation -e .",
    ]
