"""The tests of pythonfmu's stock FMI binary, in a child process (issue 22.7).

pythonfmu 0.7.0's binary corrupts the heap when a process that loaded it exits ("corrupted
double-linked list", SIGABRT): in the suite's own processes that ended ``make test`` with the
message and would hide a real heap error behind the known one. conftest.py deselects every test
that loads the stock binary (the ``binary`` = stock parametrisations of the conformance and physics
suites, the stock fixtures); this test runs exactly those in a child pytest and requires them all
to pass. Only the child's exit may show the known crash.
"""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET

from conftest import ROOT, STOCK_CHILD_ENV

KNOWN_EXIT_CRASH = "corrupted double-linked list"


def test_stock_binary_tests_pass_in_a_child_process(tmp_path):
    report = tmp_path / "stock.xml"
    env = {**os.environ, STOCK_CHILD_ENV: "1"}
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={report}", "tests"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    tail = (r.stdout[-3000:] + r.stderr[-2000:]).strip()
    assert report.is_file(), tail
    suite = ET.parse(report).getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    n, failed = int(suite.get("tests")), int(suite.get("failures")) + int(suite.get("errors"))
    assert n >= 50 and failed == 0, tail  # the conformance and physics suites' stock halves, and more
    # the child's exit: clean, or the stock binary's known heap corruption at exit and nothing else
    assert r.returncode == 0 or (r.returncode in (-6, 134) and KNOWN_EXIT_CRASH in r.stderr), (r.returncode, tail)
