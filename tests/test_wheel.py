"""A non-editable install works: build a wheel of the repository, install it into a fresh
virtualenv and run `robotctl sim`, `robotctl scan` and a command that loads a robot config by
name, from a folder outside the repository with no PYTHONPATH.

The new virtualenv gets the third-party dependencies from this interpreter's site-packages
(symlinked into one folder that a .pth file adds to its path) instead of downloading them
again: torch alone is gigabytes. The project's own packages, its dist-info and its editable
hooks are left out of that folder, so everything of the project must come from the wheel.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROJECT_PACKAGES = ("robotctl", "brain", "teleop", "hil_sim")
DIST_NAME = "op2_dyad"  # the distribution's name as it appears in dist-info folders

# What never goes into the wheel's build folder: VCS data, caches, local build output.
_NOT_SOURCES = shutil.ignore_patterns(
    ".git", "__pycache__", "*.egg-info", "build", "dist", "runs", ".pytest_cache", ".ruff_cache"
)


def _run(cmd: list, timeout: float, **kw) -> subprocess.CompletedProcess:
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    assert p.returncode == 0, f"{cmd} exited {p.returncode}\n{p.stdout[-3000:]}{p.stderr[-3000:]}"
    return p


def package_files() -> list[str]:
    """The project packages' files in the repository (tracked ones, where it is a checkout),
    relative to the repository."""
    if (REPO / ".git").exists():
        out = _run(["git", "-C", str(REPO), "ls-files", "--", *PROJECT_PACKAGES], timeout=30)
        return out.stdout.split()
    return [
        str(f.relative_to(REPO))
        for pkg in PROJECT_PACKAGES
        for f in (REPO / pkg).rglob("*")
        if f.is_file() and "__pycache__" not in f.parts
    ]


def build_wheel(tmp: Path) -> Path:
    """The wheel, built from a copy of the repository (pip builds in the source tree, and the
    repository must not get build/ and egg-info folders from a test)."""
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=_NOT_SOURCES)
    dist = tmp / "dist"
    # --no-build-isolation: setuptools from this interpreter, so no download is needed
    _run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
         "-q", "-w", str(dist), str(src)],
        timeout=120,
    )  # fmt: skip
    (wheel,) = dist.glob(f"{DIST_NAME}-*.whl")
    return wheel


def _is_project_entry(name: str) -> bool:
    return (
        name in PROJECT_PACKAGES
        or name.startswith((DIST_NAME + "-", "__editable__"))
        or name.endswith(".pth")
        or name == "__pycache__"
    )


def third_party_folder(tmp: Path) -> Path:
    """This interpreter's installed packages minus the project's own, as symlinks."""
    deps = tmp / "deps"
    deps.mkdir()
    sites = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    for site in sites:
        for entry in sorted(Path(site).iterdir()):
            if not _is_project_entry(entry.name) and not (deps / entry.name).exists():
                (deps / entry.name).symlink_to(entry)
    return deps


def fresh_venv(tmp: Path, wheel: Path, deps: Path) -> Path:
    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], timeout=60)
    py = venv / "bin" / "python"
    site = Path(
        _run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
             timeout=30).stdout.strip()
    )  # fmt: skip
    assert not list(site.glob(f"{DIST_NAME}*")), "the new virtualenv is not fresh"
    (site / "_third_party_deps.pth").write_text(f"{deps}\n")
    # this interpreter's pip installs into the new one (it has none of its own)
    _run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index",
         "-q", str(wheel)],
        timeout=120,
    )  # fmt: skip
    return venv


def _env(ports_file: Path, venv: Path) -> dict:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")
    }
    env["ROBOTCTL_SIM_PORTS"] = str(ports_file)  # where sim writes and sim:NAME looks
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return env


def _wait_for_ports(ports_file: Path, sim: subprocess.Popen, timeout: float) -> dict:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if sim.poll() is not None:
            out, err = sim.communicate()
            pytest.fail(f"robotctl sim exited {sim.returncode} before serving:\n{out}{err}")
        try:
            info = json.loads(ports_file.read_text())
            if info.get("pid") == sim.pid:
                return info
        except (OSError, ValueError):
            pass  # not written yet (it is replaced atomically, never half-written)
        time.sleep(0.1)
    pytest.fail(f"robotctl sim wrote no ports file {ports_file} in {timeout} s")


@pytest.mark.timeout(240)
def test_wheel_install_runs_sim_and_scan(tmp_path):
    wheel = build_wheel(tmp_path)
    venv = fresh_venv(tmp_path, wheel, third_party_folder(tmp_path))
    elsewhere = tmp_path / "elsewhere"  # not the repository, not the source copy
    elsewhere.mkdir()
    ports_file = tmp_path / "sim" / "ports.json"
    env = _env(ports_file, venv)
    robotctl = venv / "bin" / "robotctl"
    assert str(venv / "bin" / "python") in robotctl.read_text().splitlines()[0]

    # The project's packages are the wheel's, in the new virtualenv's site-packages.
    where = _run(
        [str(venv / "bin" / "python"), "-c",
         "import sysconfig, robotctl, brain, teleop, hil_sim\n"
         "from robotctl.robot.config import CONFIG_DIR\n"
         "print(sysconfig.get_paths()['purelib'])\n"
         "for m in (robotctl, brain, teleop, hil_sim): print(m.__file__)\n"
         "print(CONFIG_DIR)"],
        timeout=60, cwd=elsewhere, env=env,
    ).stdout.split()  # fmt: skip
    site, files, config_dir = Path(where[0]), where[1:-1], Path(where[-1])
    assert site.is_relative_to(venv)
    for f in files:
        assert Path(f).is_relative_to(site), f"{f} is not the installed copy in {site}"
    assert config_dir.is_relative_to(site)
    # Every file of the project's packages is installed: modules and data (configs) alike.
    # (A missing hil_sim/configs/sim.toml would not show below: the simulator falls back to
    # its defaults.)
    missing = [f for f in package_files() if not (site / f).is_file()]
    assert not missing, f"not in the wheel: {missing}"

    sim = subprocess.Popen(
        [str(robotctl), "sim", "--duration", "120"],  # ends by itself should the test die
        cwd=elsewhere, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        info = _wait_for_ports(ports_file, sim, timeout=60)
        assert set(info["ports"]) == {"op2_1", "op2_2", "master"}

        scan = _run([str(robotctl), "scan", "--port", "sim:op2_1"], 60, cwd=elsewhere, env=env)
        lines = scan.stdout.splitlines()
        head = next((k for k, ln in enumerate(lines) if ln.split()[:2] == ["ID", "model"]), None)
        assert head is not None, scan.stdout
        rows = {int(c[0]): c[1] for c in (line.split() for line in lines[head + 1 : -1])}
        assert rows == {**{i: "MX-28" for i in range(1, 7)}, 200: "CM-740"}, scan.stdout
        assert "7 device(s)" in scan.stdout

        # a robot config by bare name, from the installed package data
        off = _run(
            [str(robotctl), "torque", "off", "--robot", "op2_1", "--port", "sim:op2_1"],
            60, cwd=elsewhere, env=env,
        )  # fmt: skip
        assert f"op2_1 on {info['ports']['op2_1']}: torque off" in off.stdout
    finally:
        if sim.poll() is None:
            os.kill(sim.pid, signal.SIGTERM)  # a clean stop: closes the ptys, removes the file
        try:
            out, err = sim.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.kill(sim.pid, signal.SIGKILL)
            out, err = sim.communicate(timeout=30)
    assert sim.returncode == 0, out + err
    assert not ports_file.exists()
