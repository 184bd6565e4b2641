"""brain.pfsm: the one parser and sampler of P-FSM specs (synthetic data and teleop compose)."""

import math

import numpy as np
import pytest

from brain.errors import BrainError, PfsmError
from brain.pfsm import Pfsm, parse_pfsm
from brain.synthetic import PRIMITIVES, make_pfsm_dataset


@pytest.mark.parametrize(
    "spec,p_b,p_c,canonical",
    [
        ("A20B80C", 0.2, 0.8, "A20B80C"),
        ("A80B20C", 0.8, 0.2, "A80B20C"),
        ("A0B100C", 0.0, 1.0, "A0B100C"),
        ("A100B0C", 1.0, 0.0, "A100B0C"),
        ("A07B093C", 0.07, 0.93, "A7B93C"),
    ],
)
def test_parse_good_specs(spec, p_b, p_c, canonical):
    m = parse_pfsm(spec)
    assert (m.p_b, m.p_c, m.spec) == (p_b, p_c, canonical)
    assert m.transitions == {"A": {"B": p_b, "C": p_c}, "B": {"A": 1.0}, "C": {"A": 1.0}}
    assert m.labels == ("A", "B", "C")


@pytest.mark.parametrize(
    "spec,problem",
    [
        ("", "empty"),
        ("a20b80c", "upper case"),
        ("A20B70C", "must add up to 100, got 20 + 70 = 90"),
        ("A120B0C", "must add up to 100, got 120 + 0 = 120"),
        ("B20A80C", "must start with A"),
        ("C80B20A", "must start with A"),
        ("A2080C", "not of that form"),
        ("A20B80", "not of that form"),
        ("A-20B120C", "not of that form"),
        ("A20.5B79.5C", "not of that form"),
        ("A20B80CA", "not of that form"),
        (" A20B80C", "white space"),
        ("A20B80C\n", "white space"),
    ],
)
def test_parse_bad_specs_name_the_spec_and_the_problem(spec, problem):
    with pytest.raises(PfsmError) as e:
        parse_pfsm(spec)
    msg = str(e.value)
    assert msg.startswith(f"P-FSM spec {spec!r}: ") and problem in msg, msg
    if "add up" not in problem:
        assert "expected A<pB>B<pC>C" in msg  # the form is spelled out


@pytest.mark.parametrize("spec", [None, 20, b"A20B80C"])
def test_parse_refuses_non_strings(spec):
    with pytest.raises(PfsmError, match="expected a string"):
        parse_pfsm(spec)


def test_errors_are_brain_and_value_errors():
    """The CLI prints BrainErrors as one line; callers of the old ValueError still catch it."""
    for bad in (lambda: parse_pfsm("x"), lambda: Pfsm.from_p_b(1.5)):
        with pytest.raises(BrainError):
            bad()
        with pytest.raises(ValueError):
            bad()


@pytest.mark.parametrize("p_b", [-0.1, 1.5, math.nan, math.inf, "0.2", None])
def test_from_p_b_refuses_non_probabilities(p_b):
    with pytest.raises(PfsmError, match=r"p_b must be a probability in \[0, 1\]"):
        Pfsm.from_p_b(p_b)


def test_constructor_checks_the_pair():
    with pytest.raises(PfsmError, match="p_b \\+ p_c must be 1"):
        Pfsm(0.2, 0.7)
    with pytest.raises(PfsmError, match="p_c must be a probability"):
        Pfsm(0.2, -0.8)
    assert Pfsm.from_p_b(0.25).spec == "A25B75C" and Pfsm.from_p_b(1 / 3).spec == "A33B67C"


def _transitions(chains):
    counts = {}
    for labs in chains:
        for a, b in zip(labs, labs[1:], strict=False):
            counts[(a, b)] = counts.get((a, b), 0) + 1
    return counts


@pytest.mark.parametrize("spec", ["A20B80C", "A80B20C", "A50B50C"])
def test_sample_follows_the_machine(spec):
    m = parse_pfsm(spec)
    rng = np.random.default_rng(5)
    chains = [m.sample(11, rng) for _ in range(600)]
    assert all(len(c) == 11 and c[0] == "A" for c in chains)
    c = _transitions(chains)
    allowed = {("A", "B"), ("A", "C"), ("B", "A"), ("C", "A")}
    assert set(c) <= allowed, set(c) - allowed
    n_a = c[("A", "B")] + c[("A", "C")]
    assert n_a == 600 * 5  # A at every even position, a choice after each but the last
    sd = math.sqrt(m.p_b * m.p_c / n_a)
    assert abs(c[("A", "B")] / n_a - m.p_b) < 4 * sd


def test_sample_extremes_and_lengths():
    rng = np.random.default_rng(0)
    assert parse_pfsm("A0B100C").sample(7, rng) == list("ACACACA")
    assert parse_pfsm("A100B0C").sample(6, rng) == list("ABABAB")
    assert parse_pfsm("A20B80C").sample(0, rng) == []
    assert parse_pfsm("A20B80C").sample(1, rng) == ["A"]
    with pytest.raises(PfsmError, match="cannot sample -1"):
        parse_pfsm("A20B80C").sample(-1, rng)


def test_sample_is_seeded_and_draws_only_at_choices():
    """One uniform per choice (after A), none for the forced steps back to A: the stream a
    chain uses is the documented one, so seeds stay comparable between the two producers."""
    m = parse_pfsm("A20B80C")
    a = m.sample(21, np.random.default_rng(3))
    assert a == m.sample(21, np.random.default_rng(3))
    rng = np.random.default_rng(3)
    m.sample(21, rng)
    ref = np.random.default_rng(3)
    u = ref.random(10)  # 21 labels: A at 0, 2, ..., 20, a choice after the first ten
    assert rng.random() == ref.random()  # both generators are at the same point
    assert a[1::2] == ["B" if x < 0.2 else "C" for x in u]


def test_synthetic_data_chains_by_the_same_machine():
    X, L, recipe = make_pfsm_dataset(n_seq=30, n_primitives=9, p_b=0.8, seed=2, steps=5)
    assert recipe["pfsm"] == "A80B20C" and recipe["p_b"] == 0.8
    names = [[PRIMITIVES[k] for k in seq[::5]] for seq in L]
    assert all(n[0::2] == ["A"] * 5 and set(n[1::2]) <= {"B", "C"} for n in names)
    share_b = np.mean([x == "B" for n in names for x in n[1::2]])
    assert abs(share_b - 0.8) < 4 * math.sqrt(0.8 * 0.2 / (30 * 4))
    with pytest.raises(PfsmError):
        make_pfsm_dataset(n_seq=1, p_b=1.2)
