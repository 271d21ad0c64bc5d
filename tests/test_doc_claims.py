"""The numbers the README and the user guide state about runs are the ones their generating
script prints: every ``<!-- claim: NAME -->`` marker of README.md, docs/index.md and
docs/guide/*.md states the value of NAME in docs/measurements/claims.json (at the precision it
is written), the quick sources of tools/doc_claims.py re-run to the checked-in values (a change
that moves a count fails here until ``python tools/doc_claims.py --write`` is re-run and the
documents follow), and no count of transmissions, reports, packets or loops stands in those
documents without a marker.  The slow sources are re-run with ``APMPC_DOC_CLAIMS_SLOW=1``."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_tool():
    spec = importlib.util.spec_from_file_location("doc_claims", ROOT / "tools" / "doc_claims.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["doc_claims"] = module          # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


doc_claims = _load_tool()
STORED = doc_claims.load()
CLAIMS = STORED["claims"]
QUICK = [s.name for s in doc_claims.SOURCES.values() if s.speed != "slow"]
SLOW = [s.name for s in doc_claims.SOURCES.values() if s.speed == "slow"]

#: Counts that stay unmarked: protocol constants and limits of the implementation, not runs.
ALLOWED: dict[str, tuple[str, ...]] = {}


# ---- (a) the documents state the checked-in values ------------------------------------------
def test_every_marker_names_a_known_claim_and_states_its_value() -> None:
    problems = doc_claims.check_documents(CLAIMS)
    assert not problems, "\n".join(problems)


def test_the_documents_are_marked_and_every_source_is_recorded() -> None:
    """Markers were found in every document that quotes runs (the check above is not vacuous),
    and every registered source has its claims and its provenance in claims.json."""
    found = {m.document for p in doc_claims.documents() for m in doc_claims.markers(p)}
    for doc in ("README.md", "docs/index.md", "docs/guide/strategies.md",
                "docs/guide/which-scheme.md", "docs/guide/many-loops.md",
                "docs/guide/output-feedback.md", "docs/guide/results-and-certificates.md"):
        assert doc in found, doc
    for name, src in doc_claims.SOURCES.items():
        assert any(k.startswith(f"{name}.") for k in CLAIMS), name
        provenance = STORED["sources"][name]
        assert provenance["command"] == src.command and provenance["speed"] == src.speed
        assert provenance["machine"] and provenance["date"], name


def test_a_value_is_compared_at_the_precision_it_is_written() -> None:
    """The checker itself: a wrong count, a wrong digit, an unknown name and a wrong leaf of a
    JSON block are each reported; the value rounded as written passes."""
    claims = {"s.n": 13, "s.x": 0.455164, "s.t": "Theorem 3.1", "s.m.cost": 0.4552,
              "s.m.held": 12, "s.big": 19987, "s.small": 0.00037775}

    def problems(name: str, kind: str, text: str, unchecked: tuple[str, ...] = ()) -> list:
        marker = doc_claims.Marker("doc.md", 1, name, kind, text, unchecked)
        return doc_claims.check_marker(marker, claims)

    assert not problems("s.n", "value", "13 transmissions")
    assert problems("s.n", "value", "14 transmissions")
    assert not problems("s.x", "value", "0.455 instead")
    assert not problems("s.x", "value", "0.46 instead")
    assert problems("s.x", "value", "0.456 instead")
    assert not problems("s.big", "value", "19 987 boxes")
    assert not problems("s.small", "value", "3.8e-4 in these")
    assert problems("s.small", "value", "3.7e-4 in these")
    assert problems("s.unknown", "value", "13")
    assert not problems("s.t", "value", "Theorem 3.1's check")
    assert not problems("s", "code", '"m": {"cost": 0.455, "held": 12, "time": 0.1}',
                        ("m.time",))
    assert problems("s", "code", '"m": {"cost": 0.455, "held": 11}')
    assert problems("s", "code", '"m": {"cost": 0.455, "time": 0.1}')    # time: no claim


def test_the_scan_finds_an_unmarked_count_and_passes_a_marked_one() -> None:
    text = ("Algorithm 3.1 sends 13 reports in 6 s where periodic MPC needs 121.\n"
            "It sends <!-- claim: a.b -->13 reports, every 0.1 s, on 20 % of the loops.\n")
    assert [phrase for _, phrase in doc_claims.unmarked(text)] == [
        "13 reports", "sends 13", "where periodic MPC needs 121"]
    assert not doc_claims.unmarked(text.splitlines()[1])
    assert not doc_claims.unmarked(text.splitlines()[0], ("sends 13 reports in 6 s where "
                                                          "periodic MPC needs 121",))


# ---- (b) the quick sources reproduce the checked-in values ----------------------------------
@pytest.mark.parametrize("name", QUICK)
def test_quick_source_reproduces_its_checked_in_claims(name: str) -> None:
    fresh, _ = doc_claims.compute(doc_claims.SOURCES[name])
    diff = doc_claims.differences(name, fresh, CLAIMS)
    assert not diff, ("re-run `python tools/doc_claims.py --write --only " + name
                      + "` and correct the documents:\n" + "\n".join(diff))


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("APMPC_DOC_CLAIMS_SLOW"),
                    reason="slow claim sources: APMPC_DOC_CLAIMS_SLOW=1, or tools/doc_claims.py "
                           "--check")
@pytest.mark.parametrize("name", SLOW)
def test_slow_source_reproduces_its_checked_in_claims(name: str) -> None:
    fresh, _ = doc_claims.compute(doc_claims.SOURCES[name])
    diff = doc_claims.differences(name, fresh, CLAIMS)
    assert not diff, "\n".join(diff)


# ---- (c) no unmarked count ------------------------------------------------------------------
def test_no_unmarked_count_of_transmissions_reports_packets_or_loops() -> None:
    problems = doc_claims.unmarked_counts(ALLOWED)
    assert not problems, ("mark each with <!-- claim: NAME --> (tools/doc_claims.py) or, for a "
                          "thesis citation, add it to ALLOWED:\n" + "\n".join(problems))
