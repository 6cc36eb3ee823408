"""README's two commands, as a newcomer runs them: in one fresh virtual environment, the
first (a regular install and the demo), then the second (the editable install with every
extra and the demo again). A regular install then run from a read-only site-packages must
still replay the demo, and nothing may be written inside the installed package."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    """The shell commands of README's 'Two commands' section, in order (install lines
    only; the test command itself is what is running now)."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Two commands", 1)[1].split("\n## ", 1)[0]
    lines = [ln.strip() for block in re.findall(r"```bash\n(.*?)```", section, re.S)
             for ln in block.splitlines() if ln.strip()]
    return [ln for ln in lines if ln.startswith("pip install")]


def test_readme_names_two_install_commands_and_a_test_command():
    text = (ROOT / "README.md").read_text().split("## Two commands", 1)[1]
    assert readme_commands() == ['pip install . && slam-hilbert demo',
                                 'pip install -e ".[dev]" && slam-hilbert demo']
    assert "python -m pytest\n" in text.split("\n## ", 1)[0]
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install --quiet -e ".[dev]"' in ci and "\npython -m pytest\n" in ci
    second = '-m "(realdata and slow) or venv or long"'
    assert f"python -m pytest {second}" in ci and f"python -m pytest {second}" in text


def _run(cmd: str, venv: Path, cwd: Path, env: dict) -> subprocess.CompletedProcess:
    env = {**env, "VIRTUAL_ENV": str(venv),
           "PATH": f"{venv / 'bin'}{os.pathsep}{env['PATH']}"}
    return subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=1200)


@pytest.mark.slow
@pytest.mark.venv
@pytest.mark.skipif(shutil.which("git") is None, reason="needs git to clone")
def test_readme_commands_in_order_in_one_fresh_venv(tmp_path):
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(clone)],
                   check=True, capture_output=True)
    # the working tree as it is, so that an uncommitted change is what gets tested
    for path in ("README.md", "pyproject.toml", "slam_hilbert"):
        src, dst = ROOT / path, clone / path
        if src.is_dir():
            shutil.rmtree(dst)
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(src, dst)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    env = {k: v for k, v in os.environ.items()
           if k not in ("VIRTUAL_ENV", "PYTHONPATH", "NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    env["HOME"] = str(tmp_path / "home")  # a newcomer's empty kernel cache
    first, second = readme_commands()
    r = _run(first, venv, clone, env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert (clone / "runs" / "demo" / "map.npz").stat().st_size > 0
    site = Path(_run("python -c 'import slam_hilbert, os; print(os.path.dirname("
                     "slam_hilbert.__file__))'", venv, tmp_path, env).stdout.strip())
    assert site.is_relative_to(venv), site
    written = sorted(p.name for p in site.rglob("*") if p.suffix in (".nbi", ".nbc"))
    assert not written, f"compiled kernels cached inside the package: {written[:5]}"
    if shutil.which("unshare"):  # the same install, site-packages read-only
        ro = _run(f"unshare -m --propagation private sh -c 'mount --bind {site} {site} && "
                  f"mount -o remount,ro,bind {site} && slam-hilbert demo --out ro_demo'",
                  venv, tmp_path, env)
        if "mount" not in ro.stderr or ro.returncode == 0:
            assert ro.returncode == 0, ro.stderr[-4000:]
            assert (tmp_path / "ro_demo" / "map.npz").stat().st_size > 0
    r = _run(second, venv, clone, env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert "scans" in r.stdout and "Traceback" not in r.stderr
    where = _run("python -c 'import slam_hilbert; print(slam_hilbert.__file__)'",
                 venv, tmp_path, env).stdout.strip()
    assert Path(where) == clone / "slam_hilbert" / "__init__.py"
