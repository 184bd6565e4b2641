"""Training sequences from recorded episodes, chained by a probabilistic finite-state machine.

A P-FSM spec "A20B80C" means: after A comes B with 20 % and C with 80 %; after B or C comes A
(brain.pfsm parses and samples it). A sequence starts with A and chains primitives of `steps`
(40) brain steps each until `length` steps are filled (the last one cut short if length is
not a multiple). At
each primitive a recorded episode of that label is drawn uniformly at random, so the
variability in the training data is the operator's, not a synthetic one. Sequences are
written with brain.data.save_sequences: `sequences` (N_seq, length, 10) plus a JSON recipe
naming the dataset, the P-FSM, the seed, the view settings and every (label, episode) used.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from brain.pfsm import Pfsm, parse_pfsm
from robotctl.defaults import BRAIN_HZ, STEPS_PER_PRIMITIVE
from teleop.brainview import X_NAMES, dataset_views
from teleop.errors import EpisodeError, TeleopError


def compose(
    views: np.ndarray,
    view_labels: list[str],
    pfsm_spec: str | Pfsm,
    length: int,
    samples: int,
    seed: int,
) -> tuple[np.ndarray, list[list[tuple[str, int]]]]:
    """(samples, length, 10) sequences and per sequence the (label, episode) chain used."""
    pfsm = parse_pfsm(pfsm_spec) if isinstance(pfsm_spec, str) else pfsm_spec
    if length < 1 or samples < 1:
        raise TeleopError(f"--length and --samples must be >= 1 (got {length}, {samples})")
    steps = views.shape[1] if len(views) else STEPS_PER_PRIMITIVE
    by_label = {lab: [i for i, v in enumerate(view_labels) if v == lab] for lab in pfsm.labels}
    missing = [lab for lab, idx in by_label.items() if not idx]
    if missing:
        have = ", ".join(f"{k}: {len(v)}" for k, v in by_label.items())
        raise EpisodeError(
            f"the dataset has no episode labelled {', '.join(missing)} (episodes per label: {have})"
        )
    rng = np.random.default_rng(seed)
    n_prim = -(-length // steps)
    out = np.empty((samples, n_prim * steps, views.shape[2]))
    chains = []
    for s in range(samples):
        chain = []
        for p, lab in enumerate(pfsm.sample(n_prim, rng)):
            ep = by_label[lab][rng.integers(len(by_label[lab]))]
            out[s, p * steps : (p + 1) * steps] = views[ep]
            chain.append((lab, int(ep)))
        chains.append(chain)
    return out[:, :length], chains


def compose_dataset(dataset, pfsm: str, length: int, samples: int, seed: int, out: Path, **kw):
    """Compose from a Dataset and write the sequences file; returns (X, recipe)."""
    from brain.data import save_sequences

    machine = parse_pfsm(pfsm)  # a bad spec fails before the episodes are read
    views, labels = dataset_views(dataset, **kw)
    X, chains = compose(views, labels, machine, length, samples, seed)
    recipe = {
        "kind": "teleop P-FSM composition",
        "dataset": str(Path(dataset.root).resolve()),
        "dataset_episodes": len(labels),
        "pfsm": machine.spec,
        "transitions": machine.transitions,
        "length": length,
        "samples": samples,
        "seed": seed,
        "brain_hz": kw.get("hz", BRAIN_HZ),
        "steps_per_primitive": kw.get("steps", STEPS_PER_PRIMITIVE),
        "source": kw.get("source", "observation.state"),
        "dims": list(X_NAMES),
        "units": "rad for the six joints (X^pr), m for the four hand coordinates (X^ex)",
        "chains": [[f"{lab}{ep}" for lab, ep in c] for c in chains],
    }
    save_sequences(out, X, recipe)
    return X, recipe
