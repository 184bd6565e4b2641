"""P-FSM composition: structure, transition frequencies over many samples, the file format."""

import numpy as np
import pytest
from teleop_helpers import small_dataset

from brain.data import load_sequences
from brain.errors import PfsmError
from teleop.compose import compose, compose_dataset


def transitions(chains):
    counts = {}
    for chain in chains:
        labs = [lab for lab, _ in chain]
        for a, b in zip(labs, labs[1:], strict=False):
            counts[(a, b)] = counts.get((a, b), 0) + 1
    return counts


@pytest.mark.parametrize("spec,p_b", [("A20B80C", 0.2), ("A80B20C", 0.8)])
def test_teleop_compose_transition_frequencies(spec, p_b):
    views = np.random.default_rng(0).normal(size=(6, 40, 10))
    labels = list("ABCABC")
    X, chains = compose(views, labels, spec, 400, 400, seed=1)
    assert X.shape == (400, 400, 10)
    c = transitions(chains)
    # after B or C always A; every sequence starts with A
    assert c.get(("B", "B"), 0) == c.get(("B", "C"), 0) == c.get(("C", "C"), 0) == 0
    assert c.get(("A", "A"), 0) == 0
    assert all(ch[0][0] == "A" for ch in chains)
    n_a = c[("A", "B")] + c[("A", "C")]
    freq = c[("A", "B")] / n_a
    sd = np.sqrt(p_b * (1 - p_b) / n_a)
    assert abs(freq - p_b) < 4 * sd, (freq, p_b, n_a)
    # each primitive slot holds exactly one recorded episode of that label
    for s in range(3):
        for p, (lab, ep) in enumerate(chains[s]):
            assert labels[ep] == lab
            np.testing.assert_array_equal(X[s, p * 40 : (p + 1) * 40], views[ep])
    # both episodes of a label get drawn: the recorded variability is used
    used = {ep for ch in chains for _, ep in ch}
    assert used == set(range(6))


def test_teleop_compose_seeded_and_cut():
    views = np.random.default_rng(0).normal(size=(3, 40, 10))
    a, ca = compose(views, list("ABC"), "A20B80C", 130, 5, seed=3)
    b, cb = compose(views, list("ABC"), "A20B80C", 130, 5, seed=3)
    assert a.shape == (5, 130, 10) and np.array_equal(a, b) and ca == cb
    c, _ = compose(views, list("ABC"), "A20B80C", 130, 5, seed=4)
    assert not np.array_equal(a, c)


def test_teleop_compose_dataset_file(tmp_path):
    ds = small_dataset(tmp_path / "ds")
    out = tmp_path / "seqs.npz"
    X, recipe = compose_dataset(ds, "A80B20C", 400, 20, 0, out)
    Y, rec2 = load_sequences(out, n_x=10)
    np.testing.assert_allclose(X, Y)
    assert Y.shape == (20, 400, 10)
    assert rec2["pfsm"] == "A80B20C" and rec2["seed"] == 0 and len(rec2["chains"]) == 20
    assert rec2["dims"][6:] == [
        "partner_r_hand_x", "partner_r_hand_y", "partner_l_hand_x", "partner_l_hand_y"
    ]  # fmt: skip
    # primitives chain smoothly: all start and end near the common home posture
    jump = np.abs(Y[:, 39:399:40, :6] - Y[:, 40::40, :6])
    assert jump.shape == (20, 9, 6) and jump.max() < 0.02


def test_teleop_compose_refuses_a_bad_pfsm(tmp_path):
    """brain.pfsm parses the spec (tests/brain/test_brain_pfsm.py has the cases); a bad one
    fails before any episode is read, naming the spec."""
    views = np.zeros((3, 40, 10))
    for bad in ("A20B70C", "B20A80C", "A2080C", "", "a20b80c"):
        with pytest.raises(PfsmError, match=f"P-FSM spec {bad!r}"):
            compose(views, list("ABC"), bad, 40, 1, seed=0)
    with pytest.raises(PfsmError, match="must add up to 100"):
        compose_dataset(object(), "A20B70C", 40, 1, 0, tmp_path / "x.npz")
    assert not (tmp_path / "x.npz").exists()
