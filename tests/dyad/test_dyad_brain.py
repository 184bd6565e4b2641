"""brain.brain.Brain, one robot's live brain: merging, gaps, stale observations, the intention's
stamps, determinism, and the checkpoints it refuses.

A reference SlidingWindowInference built from the same checkpoint with the same seed is fed
what the brain should have made of its observations (X^ex in dims 6..9, X^pr never
observed); the brain's results must equal it exactly. Both run the fast backend, as live.
"""

from __future__ import annotations

import numpy as np
import pytest

from brain.brain import XEX_MASK, Brain, load_brain_model
from brain.errors import BrainError
from brain.inference import SlidingWindowInference
from brain.settings import BrainSettings

# Small settings: the window fills after 4 steps, so a few steps exercise its sliding.
SETTINGS = BrainSettings(window=4, iterations=3, horizon=5, seed=7)


def obs(k: int) -> np.ndarray:
    """A plausible X^ex (m) for brain step k, different at every step."""
    return np.array([0.1, 0.3, -0.1, 0.3]) + 0.02 * np.sin(0.7 * k + np.arange(4))


def reference(ckpt, settings: BrainSettings = SETTINGS) -> SlidingWindowInference:
    model, norm, _ = load_brain_model(ckpt)
    return SlidingWindowInference(
        model, window=settings.window, iterations=settings.iterations, lr=settings.lr,
        horizon=settings.horizon, mask=XEX_MASK, normaliser=norm, seed=settings.seed,
        sample=settings.sample, backend=settings.backend,
    )  # fmt: skip


def block(values: list[np.ndarray | None]) -> tuple[np.ndarray, np.ndarray]:
    """(x, mask) of consecutive window steps; None = a step with no observation."""
    x = np.full((len(values), 10), np.nan)
    m = np.zeros((len(values), 10), bool)
    for i, v in enumerate(values):
        if v is not None:
            x[i, 6:] = v
            m[i, 6:] = True
    return x, m


def same(a, b) -> None:
    np.testing.assert_array_equal(a.prediction, b.prediction)
    np.testing.assert_array_equal(a.X_window, b.X_window)
    assert a.F == b.F and a.kl == b.kl


@pytest.fixture(scope="module")
def ckpt(dyad_checkpoints):
    return dyad_checkpoints[0]


def test_one_observation_per_step_is_sliding_window_inference_on_xex(ckpt):
    brain, ref = Brain(ckpt, SETTINGS), reference(ckpt)
    for k in range(6):
        bs = brain.step([(k, obs(k))])
        r = ref.step(*block([obs(k)]))
        same(bs.result, r)
        assert (bs.step, bs.consumed, bs.observed, bs.stale) == (k, 1, 1, 0)
        np.testing.assert_array_equal(bs.observation, obs(k))
    assert bs.result.t == 6 and bs.result.window_start == 2  # window 4 over steps 2..5


def test_pending_observations_merge_into_one_step_and_shift_the_window(ckpt):
    brain, ref = Brain(ckpt, SETTINGS), reference(ckpt)
    brain.step([(0, obs(0))])
    ref.step(*block([obs(0)]))
    # a worker that fell behind finds steps 1..3 pending, handed over in any order
    bs = brain.step([(3, obs(3)), (1, obs(1)), (2, obs(2))])
    same(bs.result, ref.step(*block([obs(1), obs(2), obs(3)])))
    assert (bs.step, bs.consumed, bs.observed) == (3, 3, 3)
    assert bs.result.t == 4 and bs.result.window_start == 0
    # the window (4) is full: consuming 3 more steps at once slides it by 3
    bs = brain.step([(k, obs(k)) for k in (4, 5, 6)])
    same(bs.result, ref.step(*block([obs(4), obs(5), obs(6)])))
    assert (bs.step, bs.consumed) == (6, 3)
    assert bs.result.t == 7 and bs.result.window_start == 3
    np.testing.assert_array_equal(bs.observation, obs(6))


def test_a_missing_step_enters_the_window_unobserved(ckpt):
    brain, ref = Brain(ckpt, SETTINGS), reference(ckpt)
    brain.step([(0, obs(0))])
    ref.step(*block([obs(0)]))
    bs = brain.step([(1, obs(1)), (3, obs(3))])  # step 2's datagram was lost
    same(bs.result, ref.step(*block([obs(1), None, obs(3)])))
    assert (bs.step, bs.consumed, bs.observed) == (3, 3, 2)
    # a gap is masked, not zero-filled: whatever step 2 "was" makes no difference ...
    masked = Brain(ckpt, SETTINGS)
    masked.step([(0, obs(0))])
    same(masked.step([(1, obs(1)), (2, np.full(4, np.nan)), (3, obs(3))]).result, bs.result)
    # ... whereas an observed step 2 does
    seen = Brain(ckpt, SETTINGS)
    seen.step([(0, obs(0))])
    other = seen.step([(1, obs(1)), (2, obs(2)), (3, obs(3))]).result
    assert not np.array_equal(other.prediction, bs.result.prediction)


def test_stale_observations_are_dropped_and_counted(ckpt):
    brain, clean = Brain(ckpt, SETTINGS), Brain(ckpt, SETTINGS)
    for k in range(3):
        brain.step([(k, obs(k))])
        clean.step([(k, obs(k))])
    # steps 1 and 2 again (late duplicates, with other values) beside the new step 3
    bs = brain.step([(1, obs(9)), (3, obs(3)), (2, obs(8))])
    assert (bs.step, bs.consumed, bs.observed, bs.stale) == (3, 1, 1, 2)
    same(bs.result, clean.step([(3, obs(3))]).result)  # they never entered the window
    # only stale ones: no step is taken; they are counted with the next step
    assert brain.step([(0, obs(0)), (3, obs(3))]) is None
    bs = brain.step([(4, obs(4))])
    assert (bs.step, bs.stale) == (4, 2)
    same(bs.result, clean.step([(4, obs(4))]).result)
    assert brain.step([]) is None
    assert brain.step([(5, obs(5))]).stale == 0  # each stale observation counted once
    assert brain.step([(2, obs(2))]) is None
    assert brain.stale_dropped == 5  # the running total, also of those no step reported yet


def test_intention_is_stamped_with_the_steps_it_is_for(ckpt):
    brain = Brain(ckpt, SETTINGS)
    for k, group in ((0, [0]), (4, [1, 2, 4]), (5, [5])):
        bs = brain.step([(j, obs(j)) for j in group])
        assert bs.step == k
        np.testing.assert_array_equal(bs.times_steps, np.arange(k + 1, k + 1 + SETTINGS.horizon))
        pred = bs.result.prediction
        assert pred.shape == (SETTINGS.horizon, 10)
        np.testing.assert_array_equal(bs.intention, pred[:, :6])  # X^pr, rad
        np.testing.assert_array_equal(bs.expected, pred[:, 6:])  # X^ex it expects to see
        assert np.isfinite(bs.intention).all()


def test_deterministic_for_a_seed_and_warm_leaves_the_state_alone(ckpt):
    def run(seed: int, warm: bool) -> list[np.ndarray]:
        b = Brain(ckpt, BrainSettings(window=4, iterations=3, horizon=5, seed=seed))
        if warm:
            b.warm()
        return [b.step([(k, obs(k))]).intention for k in range(6)]

    a, b, c = run(7, False), run(7, True), run(8, False)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, z) for x, z in zip(a, c, strict=True))


def test_first_posture_is_the_priors_first_step(ckpt):
    brain = Brain(ckpt, SETTINGS)
    q = brain.first_posture()
    assert q.shape == (6,) and np.isfinite(q).all()
    np.testing.assert_array_equal(q, Brain(ckpt, SETTINGS).first_posture())
    assert brain.next_step == 0  # asking for it takes no step


@pytest.mark.parametrize(
    "which, words",
    [
        ("missing", ["no such checkpoint"]),
        ("corrupt", ["not a readable checkpoint"]),
        ("n_x 6", ["n_x = 6", "trained without X^ex dims", "n_x = 10", "partner_r_hand_x"]),
        ("n_x 8", ["n_x = 8", "n_x = 10", "r_shoulder_pitch"]),
    ],
)
def test_bad_checkpoints_are_refused_naming_file_and_problem(bad_checkpoints, which, words):
    path = bad_checkpoints[which]
    with pytest.raises(BrainError) as e:
        Brain(path, SETTINGS)
    msg = str(e.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, msg
    if which == "n_x 8":
        assert "X^ex dims?" not in msg  # the hint is for a 6-wide network only
