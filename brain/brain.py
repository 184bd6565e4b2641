"""One robot's brain in the dyad: observations of its partner in, an intention out.

The same code runs inside a live brain worker (brain/worker.py, a process per robot, behind
the controller's servo-rate buffer) and in the lockstep experiments (two brains stepped
together without a wire). It wraps SlidingWindowInference with the dyad's conventions:

- X = (X^pr, X^ex): the robot's own 6 joint angles and the 4 hand-tip coordinates of its
  partner as seen by it. Only X^ex is observed (the accuracy term covers those 4 dims); the
  robot's own joints are never fed back: X^pr is what the brain intends.
- Brain step k belongs to time t0 + k / brain_hz. Observations arrive stamped with their
  step. A brain that falls behind takes every pending observation at once (the window shifts
  by several steps); a step with no observation (a datagram lost) enters the window
  unobserved (masked); an observation for a step already consumed is stale and dropped.
- The intention is X^pr of the prior rollout from the window's end: joint targets for steps
  k+1 .. k+horizon, in radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from brain.checkpoint import load_checkpoint, model_from_checkpoint
from brain.errors import BrainError
from brain.inference import InferenceResult, SlidingWindowInference
from brain.model import zero_eps
from brain.settings import BrainSettings
from robotctl.defaults import N_JOINTS as N_PR  # X^pr: the robot's own joint angles (rad)
from robotctl.defaults import N_X
from robotctl.defaults import N_XEX as N_EX  # X^ex: the partner's hand tips as it sees them (m)
from robotctl.robot.config import JOINT_NAMES
from robotctl.robot.kinematics import XEX_NAMES

XEX_MASK = np.array([False] * N_PR + [True] * N_EX)


@dataclass
class BrainStep:
    """What one brain step consumed and produced."""

    step: int  # the newest brain step consumed (k)
    consumed: int  # window steps added (observed ones plus gaps)
    observed: int  # of which had an observation
    stale: int  # observations dropped because their step was already consumed
    times_steps: np.ndarray  # (horizon,) int: the steps the intention is for, k+1 ..
    intention: np.ndarray  # (horizon, N_PR) rad: X^pr of the prior rollout
    expected: np.ndarray  # (horizon, N_EX): X^ex the brain expects to see
    observation: np.ndarray  # (N_EX,) the newest observation (NaN if step k had none)
    result: InferenceResult


def load_brain_model(path):
    """Model and normaliser of a dyad brain's checkpoint, refused with a clear error when it
    cannot drive an OP2 in the dyad (missing, unreadable, or not 6 joints + 4 X^ex dims)."""
    ckpt = load_checkpoint(path)
    model, norm = model_from_checkpoint(ckpt)
    n_x = model.config.n_x
    if n_x != N_X:
        extra = " (trained without X^ex dims?)" if n_x == N_PR else ""
        raise BrainError(
            f"{path}: network of n_x = {n_x}{extra}; a dyad brain needs n_x = {N_X}: "
            f"{N_PR} joint angles ({', '.join(JOINT_NAMES)}) then {N_EX} X^ex dims "
            f"({', '.join(XEX_NAMES)})"
        )
    return model, norm, ckpt


class Brain:
    def __init__(self, checkpoint, settings: BrainSettings | None = None):
        self.settings = s = settings or BrainSettings()
        self.checkpoint = str(checkpoint)
        self.model, self.normaliser, ckpt = load_brain_model(checkpoint)
        self.w = [lc.w for lc in self.model.config.layers]
        self.trained_epochs = int(ckpt["epoch"])
        self.inference = self._new_inference(s.seed)
        self.next_step = 0  # the brain step the next window entry is for
        self._stale_pending = 0  # stale observations seen in calls that took no step
        self.stale_dropped = 0  # every stale observation so far (taken step or not)

    def _new_inference(self, seed: int) -> SlidingWindowInference:
        s = self.settings
        return SlidingWindowInference(
            self.model, window=s.window, iterations=s.iterations, lr=s.lr, horizon=s.horizon,
            mask=XEX_MASK, normaliser=self.normaliser, seed=seed, sample=s.sample,
            backend=s.backend,
        )  # fmt: skip

    def warm(self, steps: int = 3) -> None:
        """Run the kernels on a scratch instance at the full window (compiled code loaded,
        caches and memory touched), so the run's first step is as fast as any other. The
        brain's own state is untouched."""
        scratch = self._new_inference(self.settings.seed + 1)
        x = np.full((self.settings.window, N_X), np.nan)
        x[:, N_PR:] = self.normaliser.denormalise(np.zeros((1, N_X)))[0, N_PR:]
        scratch.step(x)  # the window filled at once
        for _ in range(steps):
            scratch.step(x[:1])

    @torch.no_grad()
    def first_posture(self) -> np.ndarray:
        """(N_PR,) rad: X^pr of the prior's first step (t = 1, mean path): where the robot is
        brought before the dyad starts, so its brain's first intention continues from it."""
        cfg = self.model.config
        dtype = self.model.W_out.weight.dtype
        out = self.model.prior_rollout(zero_eps(cfg, 1, 1, dtype), prior_first=True)
        X = self.normaliser.denormalise(out.X[0].numpy())
        return X[0, :N_PR].copy()

    def step(self, observations) -> BrainStep | None:
        """observations: iterable of (step, values (N_EX,)) in any order, possibly with gaps
        or stale ones. None when nothing new was observed (no step taken)."""
        fresh: dict[int, np.ndarray] = {}
        stale = 0
        for k, v in observations:
            k = int(k)
            if k < self.next_step:
                stale += 1
                continue
            fresh[k] = np.asarray(v, dtype=np.float64).reshape(N_EX)
        self.stale_dropped += stale
        if not fresh:
            self._stale_pending += stale
            return None
        stale, self._stale_pending = stale + self._stale_pending, 0
        last = max(fresh)
        n = last - self.next_step + 1
        x = np.full((n, N_X), np.nan)
        mask = np.zeros((n, N_X), bool)
        for k, v in fresh.items():
            i = k - self.next_step
            x[i, N_PR:] = v
            mask[i, N_PR:] = np.isfinite(v).all()
        res = self.inference.step(x, mask)
        self.next_step = last + 1
        pred = res.prediction
        return BrainStep(
            step=last,
            consumed=n,
            observed=len(fresh),
            stale=stale,
            times_steps=np.arange(last + 1, last + 1 + len(pred)),
            intention=pred[:, :N_PR].copy(),
            expected=pred[:, N_PR:].copy(),
            observation=x[-1, N_PR:].copy(),
            result=res,
        )
