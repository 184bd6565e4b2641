"""The probabilistic finite-state machine (P-FSM) that chains primitives into sequences.

A spec "A20B80C" reads: after A comes B with 20 % and C with 80 %; after B or C comes A
again; a sequence starts with A (the study's R1 machine; R2's is A80B20C). Both producers of
training data sample their primitive chains here: brain.synthetic (made-up primitives) and
teleop.compose (recorded episodes).

Sampling draws one uniform number from the generator per transition that has a choice (only
those out of A) and none for the forced ones, so a seed gives the same chain every time.
"""

from __future__ import annotations

import math
import numbers
import re
from dataclasses import dataclass

import numpy as np

from brain.errors import PfsmError
from robotctl.defaults import PRIMITIVES

_SPEC = re.compile(r"A(\d+)B(\d+)C")
_FORM = "A<pB>B<pC>C with whole percentages pB + pC = 100, e.g. A20B80C or A80B20C"


def _check_p(name: str, p) -> None:
    if not (isinstance(p, numbers.Real) and math.isfinite(p) and 0.0 <= p <= 1.0):
        raise PfsmError(f"P-FSM {name} must be a probability in [0, 1], got {p!r}")


@dataclass(frozen=True)
class Pfsm:
    """After A: B with probability p_b, C with p_c (= 1 - p_b); after B or C: A."""

    p_b: float
    p_c: float  # kept as the spec gives it, so a recipe shows 0.93 and not 1 - 0.07

    def __post_init__(self):
        _check_p("p_b", self.p_b)
        _check_p("p_c", self.p_c)
        if abs(self.p_b + self.p_c - 1.0) > 1e-9:
            raise PfsmError(f"P-FSM p_b + p_c must be 1, got {self.p_b} + {self.p_c}")

    @classmethod
    def from_p_b(cls, p_b: float) -> Pfsm:
        _check_p("p_b", p_b)
        return cls(p_b, 1.0 - p_b)

    @property
    def spec(self) -> str:
        """The spec in whole percentages (rounded when p_b is not a whole percentage)."""
        return f"A{round(100 * self.p_b)}B{round(100 * self.p_c)}C"

    @property
    def labels(self) -> tuple[str, ...]:
        return PRIMITIVES

    @property
    def transitions(self) -> dict[str, dict[str, float]]:
        """{'A': {'B': p_b, 'C': p_c}, 'B': {'A': 1.0}, 'C': {'A': 1.0}}."""
        return {"A": {"B": self.p_b, "C": self.p_c}, "B": {"A": 1.0}, "C": {"A": 1.0}}

    def sample(self, n: int, rng: np.random.Generator) -> list[str]:
        """n primitive labels, starting with A."""
        if n < 0:
            raise PfsmError(f"P-FSM {self.spec}: cannot sample {n} primitives")
        table = self.transitions
        labels = ["A"][:n]
        while len(labels) < n:
            nxt = sorted(table[labels[-1]].items())
            if len(nxt) == 1:  # a forced step: no draw, so the stream depends on choices only
                labels.append(nxt[0][0])
                continue
            u = rng.random()
            choice = nxt[-1][0]  # the rest of [0, 1), whatever the rounding of the sum
            acc = 0.0
            for name, p in nxt[:-1]:
                acc += p
                if u < acc:
                    choice = name
                    break
            labels.append(choice)
        return labels


def parse_pfsm(spec: str) -> Pfsm:
    """'A20B80C' -> Pfsm(p_b=0.2, p_c=0.8); PfsmError naming the spec and the problem."""
    if not isinstance(spec, str):
        raise PfsmError(f"P-FSM spec {spec!r}: expected a string of the form {_FORM}")
    m = _SPEC.fullmatch(spec)
    if m is None:
        if not spec:
            problem = "empty"
        elif _SPEC.fullmatch(spec.upper()):
            problem = "the labels are upper case"
        elif spec != spec.strip():
            problem = "white space around it"
        elif not spec.startswith("A"):
            problem = "it must start with A (every chain does)"
        else:
            problem = "not of that form"
        raise PfsmError(f"P-FSM spec {spec!r}: {problem}; expected {_FORM}")
    pb, pc = int(m.group(1)), int(m.group(2))
    if pb + pc != 100:
        raise PfsmError(
            f"P-FSM spec {spec!r}: the percentages after A must add up to 100, "
            f"got {pb} + {pc} = {pb + pc}"
        )
    return Pfsm(pb / 100, pc / 100)
