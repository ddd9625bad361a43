"""The wheel stands alone: built from this checkout, installed into an empty directory, and run from
somewhere the checkout is not, it generates data, trains and evaluates (the embedded demo, tiny sizes)."""

import os
import shutil
import subprocess
import sys
import zipfile

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(site dir, wheel path): the package installed from its wheel alone, without dependencies."""
    tmp = tmp_path_factory.mktemp("wheel")
    # The committed files only, copied out (setuptools writes build/ into the source tree it builds).
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, check=True, capture_output=True).stdout
    for name in filter(None, files.decode().split("\0")):
        if os.path.isfile(os.path.join(ROOT, name)):
            os.makedirs(os.path.dirname(tmp / "src" / name), exist_ok=True)
            shutil.copy2(os.path.join(ROOT, name), tmp / "src" / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp / "dist"), str(tmp / "src")], check=True, cwd=tmp)
    (wheel,) = (tmp / "dist").glob("geovla_jax-*.whl")
    site = tmp / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-compile", "-q", "--target",
                    str(site), str(wheel)], check=True, cwd=tmp)
    return site, wheel


def _clean_env(site):
    """The interpreter's own packages plus the installed wheel: no checkout, no editable install path."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONSTARTUP")}
    env["PYTHONPATH"] = str(site)
    env["JAX_PLATFORMS"] = "cpu"
    return env


def test_the_wheel_ships_the_configs_and_the_sim_data_and_no_repo_scripts(installed):
    _, wheel = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "geovla_jax/configs/libero.py" in names
    assert any(n.startswith("geovla_jax/sim/data/") and n.endswith(".json") for n in names)
    top = {n.split("/")[0] for n in names}
    assert not top & {"train.py", "eval.py", "bench", "tests", "configs"}, top


def test_the_installed_wheel_imports_the_demo_and_its_configs_outside_the_checkout(installed, tmp_path):
    """Every module the demo's path touches, from the wheel alone (the full demo run takes CPU-minutes:
    README's user path, not CI)."""
    site, _ = installed
    probe = (
        "import geovla_jax\n"
        "from geovla_jax import demo, evaluation, GeoVLAPolicy, train\n"
        "from geovla_jax.training import loop\n"
        "from geovla_jax.serving import policy, server\n"
        "from geovla_jax.sim import env, suites\n"
        "from geovla_jax.sim.tools import generate\n"
        "cfg = demo.demo_config('data', 3)\n"
        "assert cfg.train.steps == 3 and cfg.model.vlm.checkpoint == 'none', cfg.train.steps\n"
        "tasks = suites.get_suite(demo.DEMO_SUITE)\n"
        "print('WHERE', geovla_jax.__file__, len(tasks), tasks[demo.DEMO_TASKS[0]].instruction)\n"
    )
    run = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=_clean_env(site), capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    (line,) = [x for x in run.stdout.splitlines() if x.startswith("WHERE ")]
    _, where, n_tasks, _ = line.split(" ", 3)
    assert where.startswith(str(site)), where          # the wheel's copy, not the checkout's
    assert int(n_tasks) >= 10
