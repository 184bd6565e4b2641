"""The scripted operator's primitives: home to home, smooth, distinct, varied, with tremor."""

import numpy as np

from hil_sim.operator import HOME, LABELS, demonstration
from robotctl.robot.config import load_robot_config


def performances(label, n=40, seed=0, steps=200):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = demonstration(label, rng)
        t = np.linspace(0, d.total, steps)
        out.append((d, d.posture(t)))
    return out


def test_teleop_operator_primitives():
    cfg = load_robot_config("master")
    lo = np.array([j.min for j in cfg.joints])
    hi = np.array([j.max for j in cfg.joints])
    means = {}
    for label in LABELS:
        perf = performances(label, seed=LABELS.index(label))
        durations = np.array([d.total for d, _ in perf])
        assert durations.std() > 0.1  # timing varies between demonstrations
        qs = np.stack([q for _, q in perf])  # (n, steps, 6), time-normalised
        for d, q in perf:
            np.testing.assert_allclose(q[0], HOME, atol=1e-9)
            np.testing.assert_allclose(q[-1], HOME, atol=1e-9)
            assert (q > lo).all() and (q < hi).all()
            fine = d.posture(np.arange(0, d.total, 0.001))
            vel = np.abs(np.diff(fine, axis=0)) / 0.001
            assert vel.max() < 4.0  # rad/s: smooth, human-like speeds
        peak = np.abs(qs - HOME).max(axis=1)  # (n, 6) amplitude per demonstration
        assert peak.max() > np.radians(40)  # a real movement
        assert (peak.std(axis=0)[peak.mean(axis=0) > 0.3] > 0.01).all()  # amplitude varies
        means[label] = qs.mean(axis=0)
        spread = np.sqrt(((qs - means[label]) ** 2).mean())
        for other, m in means.items():
            if other != label:  # distinct: far apart compared with their own variation
                assert np.sqrt(((means[label] - m) ** 2).mean()) > 2 * spread, (label, other)


def test_teleop_operator_tremor():
    d = demonstration("A", np.random.default_rng(1))
    t = np.arange(0, d.total, 0.002)
    q = d.posture(t)
    mid = (t > d.hold + 0.3 * d.duration) & (t < d.hold + 0.7 * d.duration)
    x = q[mid, 0] - np.convolve(q[mid, 0], np.ones(25) / 25, mode="same")  # minus 20 Hz trend
    x = x[25:-25]
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    f = np.fft.rfftfreq(len(x), 0.002)
    band = (f > 7.5) & (f < 11.5)
    assert spec[band].max() > 5 * np.median(spec[f > 20])  # a tremor peak at 8-11 Hz
    amp = np.std(x) * np.sqrt(2)
    assert np.radians(0.05) < amp < np.radians(1.5)  # a little tremor, not a shake
