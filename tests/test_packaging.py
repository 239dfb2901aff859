# The appliance as a wheel: example profiles shipped as package data, `profiles init`, a demo from the wheel.
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

from appliance.config import examples
from appliance.config.profiles import load_cell_profile, load_product_profile
from appliance.errors import ProfileError

ROOT = Path(__file__).resolve().parents[1]
WHEEL_TEST_TIMEOUT_S = 900


def test_examples_are_the_source_trees_profiles():
    names = sorted(p.name for p in examples.examples())
    assert names == sorted(p.name for p in (ROOT / "profiles").glob("*_*.toml"))
    assert "cell_sim.toml" in names


def test_init_writes_loadable_profiles_and_refuses_to_overwrite(tmp_path):
    dest = tmp_path / "etc-appliance"
    written = examples.init(dest)
    assert sorted(p.name for p in written) == sorted(p.name for p in examples.examples())
    load_cell_profile(dest / "cell_example_real.toml")
    load_product_profile(dest / "product_A.toml")
    (dest / "cell_sim.toml").write_text("# edited by the plant engineer\n")
    with pytest.raises(ProfileError, match=r"would overwrite .*cell_sim\.toml.*--force"):
        examples.init(dest)
    assert (dest / "cell_sim.toml").read_text() == "# edited by the plant engineer\n"  # nothing written
    examples.init(dest, force=True)
    assert (dest / "cell_sim.toml").read_bytes() == examples.example_path("cell_sim.toml").read_bytes()


def test_init_into_a_file_is_refused(tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(ProfileError, match="not a directory"):
        examples.init(f)


@pytest.mark.timeout(WHEEL_TEST_TIMEOUT_S)
def test_a_wheel_install_runs_the_demo(tmp_path):
    """Build the wheel, install it (not editable) into a fresh venv, and run a short demo outside the tree."""
    # Built from a copy: setuptools leaves a build/ folder in the tree it builds.
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv*", "build", "*.egg-info", "__pycache__", ".pytest_cache", ".ruff_cache", "out"))
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(src)],
                   check=True, timeout=300, capture_output=True)
    (wheel,) = wheels.glob("food_appliance-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    # The dependencies are this environment's (a path line in a .pth file: its own .pth files, among them the
    # tree's editable install, are not read), so pip installs the wheel alone and `pip check` proves that the
    # wheel's declared requirements are met by the versions this suite runs on.
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    Path(purelib, "_suite_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)], check=True, timeout=300,
                   capture_output=True)
    check = subprocess.run([str(py), "-m", "pip", "check"], capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    app = str(env_dir / "bin" / "appliance")

    def run(*argv: str, timeout_s: float = 60) -> subprocess.CompletedProcess[str]:
        return subprocess.run(list(argv), cwd=work, env=env, capture_output=True, text=True,
                              timeout=timeout_s)

    version = run(app, "--version")
    assert version.returncode == 0 and version.stdout.startswith("appliance "), version.stderr
    init = run(app, "profiles", "init", str(work / "etc"))
    assert init.returncode == 0, init.stderr
    assert (work / "etc" / "cell_example_real.toml").is_file()
    demo = run(app, "demo", "--products", "1", "--time-scale", "4", "--state-dir", str(work / "state"),
               timeout_s=WHEEL_TEST_TIMEOUT_S - 300)
    assert demo.returncode == 0, demo.stdout[-2000:] + demo.stderr[-2000:]
    assert "site-packages" in run(str(py), "-c", "import appliance; print(appliance.__file__)").stdout
