"""`nao-session demo` from an installed wheel, outside the checkout: the bundled scenario and story
ship with the package (pyproject's data-files), and the demo says where it wrote its log."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO


@pytest.mark.slow
def test_demo_runs_from_an_installed_wheel_outside_the_checkout(tmp_path: Path) -> None:
    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(REPO)],
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("nao_session-*.whl")
    # A fresh environment of its own (pip into this one would replace the checkout's editable
    # install); the dependencies come from this interpreter's site-packages through a .pth line.
    env = tmp_path / "env"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env)], check=True, timeout=120)
    (site,) = env.glob("lib/python*/site-packages")
    (site / "dependencies.pth").write_text("\n".join(p for p in sys.path if p.endswith("site-packages")) + "\n")
    install = subprocess.run([sys.executable, "-m", "pip", "--python", str(env / "bin" / "python"), "install", "-q",
                              "--no-deps", str(wheel)], capture_output=True, text=True, timeout=600)
    assert install.returncode == 0, install.stderr
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    done = subprocess.run([str(env / "bin" / "nao-session"), "demo", "--seed", "3", "--rerun", "off"],
                          cwd=elsewhere, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    log_line = next(line for line in done.stdout.splitlines() if line.startswith("log: "))
    log = Path(log_line.removeprefix("log: "))
    assert log.is_absolute() and log.is_file() and log.parent == (elsewhere / "logs").resolve()
    where = subprocess.run([str(env / "bin" / "python"), "-c", "import runtime; print(runtime.__file__)"],
                           cwd=elsewhere, capture_output=True, text=True, timeout=60)
    assert where.stdout.strip().startswith(str(site)), "the demo ran the installed copy"
    from runtime.log.reader import read_log

    metadata = read_log(log).metadata["session"]
    assert metadata["scenario_path"].startswith(str(env / "share" / "nao-session" / "scenarios"))
    assert metadata["story_path"].startswith(str(env / "share" / "nao-session" / "stories"))
