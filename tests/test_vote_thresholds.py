"""`benchmarks/vote_thresholds.py`: a rule's outcome read from the loose run."""

from __future__ import annotations

from types import ModuleType

import pytest
from benchmark_scripts import load_script

from viewfinder.service.search.preverify import PreverifyOptions


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return load_script("vote_thresholds")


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
