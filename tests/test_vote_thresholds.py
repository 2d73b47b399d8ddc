"""`benchmarks/vote_thresholds.py`: a rule's outcome read from the loose run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

from viewfinder.service.search.preverify import PreverifyOptions

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "vote_thresholds.py"


@pytest.fixture(scope="module")
def script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("vote_thresholds", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # NamedTuple looks its module up
    spec.loader.exec_module(module)
    return module


def test_a_rule_verifies_the_candidates_its_votes_pass(script: ModuleType) -> None:
    c = script.Candidate
    # rank, votes, inliers (-1: not verified by the loose run), relevant
    rows = [c(0, 1, 0, False), c(1, 5, 40, True), c(2, 2, 0, False), c(3, 12, 15, True)]
    rule = PreverifyOptions(candidates=4, head=2, head_votes=3, min_votes=10, fallback=4)
    # The head needs 3 votes (rank 1 passes, rank 0 not), past it 10 (rank 3 passes).
    assert script.outcome(rows, rule, min_inliers=12) == (2, 2)
    # Nothing verifies under a strict rule: the fallback verifies the rest of the first 4.
    strict = PreverifyOptions(candidates=4, head=0, head_votes=0, min_votes=100, fallback=4)
    assert script.outcome(rows, strict, min_inliers=12) == (4, 2)
    # A fallback over the first 2 verifies only those.
    short = PreverifyOptions(candidates=4, head=0, head_votes=0, min_votes=100, fallback=2)
    assert script.outcome(rows, short, min_inliers=12) == (2, 1)
