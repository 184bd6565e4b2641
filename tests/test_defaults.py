"""robotctl.defaults: the shared numbers agree with the facts they stand for, and the bottom
modules (defaults, fileio) stay importable from every layer (standard library only)."""

import ast
import sys
from pathlib import Path

import pytest

from brain.model import PVRNNConfig
from brain.pfsm import parse_pfsm
from robotctl import defaults
from robotctl.robot.config import JOINT_NAMES, load_robot_config
from robotctl.robot.kinematics import XEX_NAMES
from teleop.brainview import X_NAMES

ROOT = Path(__file__).resolve().parents[1]


def test_counts_match_the_named_facts():
    assert len(JOINT_NAMES) == defaults.N_JOINTS
    assert len(XEX_NAMES) == defaults.N_XEX
    assert len(X_NAMES) == defaults.N_X == PVRNNConfig.paper(1.0).n_x


def test_brain_numbers_are_consistent():
    assert defaults.BRAIN_DT_S == 0.1 and defaults.BRAIN_HZ * defaults.BRAIN_DT_S == 1.0
    assert defaults.SEQUENCE_STEPS == 400 == defaults.GENERATION_STEPS
    assert parse_pfsm(defaults.PFSM).spec == defaults.PFSM
    assert defaults.WINDOW <= defaults.SEQUENCE_STEPS


@pytest.mark.parametrize("name", ["op2_1", "op2_2", "master"])
def test_shipped_configs_run_at_the_servo_rate(name):
    cfg = load_robot_config(name)
    assert cfg.rate_hz == defaults.SERVO_RATE_HZ
    assert defaults.RATE_HZ_MIN <= cfg.rate_hz <= defaults.RATE_HZ_MAX


@pytest.mark.parametrize(
    "module,allowed",
    [("robotctl/defaults.py", set()), ("robotctl/fileio.py", {"robotctl.errors"})],
)
def test_bottom_modules_import_only_the_standard_library(module, allowed):
    tree = ast.parse((ROOT / module).read_text())
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names.append("." * node.level + (node.module or ""))
    bad = [n for n in names if n.split(".")[0] not in sys.stdlib_module_names and n not in allowed]
    assert not bad, f"{module} imports {bad}: it must stay importable from layer 0/1"
