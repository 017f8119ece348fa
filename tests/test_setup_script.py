"""scripts/setup.sh in a sandbox, with apt, dpkg and Python faked on PATH: python3-venv is installed where
`python3 -m venv` fails (a bare Debian or Ubuntu), and not asked for where venvs work."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

if Path("/opt/ros/jazzy/setup.bash").is_file():
    pytest.skip("a system ROS makes setup.sh use /usr/bin/python3, which cannot be faked on PATH",
                allow_module_level=True)

FAKES = {
    # installed packages are files in $STATE; the EGL ones are there from the start
    "dpkg-query": '[ -f "$STATE/${@: -1}" ] && printf "install ok installed"; exit 0',
    "apt-get": 'echo "apt-get $*" >> "$STATE/log"; if [ "$1" = install ]; then for p in "$@"; do '
               'case $p in -*|install) ;; *) touch "$STATE/$p";; esac; done; fi',
    "sudo": '"$@"',
    # python3 -m venv DIR: fails like Debian's without python3-venv, else makes DIR/bin/python (a no-op)
    "python3": 'if [ "$1 $2" = "-m venv" ]; then dir=${@: -1}; '
               'if [ ! -f "$STATE/python3-venv" ] && [ -z "$VENV_WORKS" ]; then '
               'echo "ensurepip is not available" >&2; exit 1; fi; '
               'mkdir -p "$dir/bin"; printf "#!/bin/sh\\nexit 0\\n" > "$dir/bin/python"; chmod +x "$dir/bin/python"; '
               'echo "venv $dir" >> "$STATE/log"; fi',
}


def _run(tmp_path: Path, venv_works: bool) -> tuple[subprocess.CompletedProcess, str]:
    repo, bin_, state = tmp_path / "repo", tmp_path / "bin", tmp_path / "state"
    (repo / "scripts").mkdir(parents=True)
    for f in ("requirements.txt", "requirements-ros.txt", "setup.py", "package.xml", "scripts/setup.sh"):
        shutil.copy(REPO / f, repo / f)
    bin_.mkdir()
    state.mkdir()
    for pkg in ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libgles2"):
        (state / pkg).touch()
    for name, body in FAKES.items():
        (bin_ / name).write_text(f"#!/bin/bash\n{body}\n")
        (bin_ / name).chmod(0o755)
    env = {"PATH": f"{bin_}:/usr/bin:/bin", "STATE": str(state), "HOME": str(tmp_path)}
    if venv_works:
        env["VENV_WORKS"] = "1"
    r = subprocess.run(["bash", str(repo / "scripts" / "setup.sh")], env=env, capture_output=True, text=True,
                       timeout=60)
    log = (state / "log").read_text() if (state / "log").exists() else ""
    return r, log


def test_python3_venv_is_installed_where_venv_fails(tmp_path):
    r, log = _run(tmp_path, venv_works=False)
    assert r.returncode == 0 and "setup: done" in r.stdout, r.stdout + r.stderr
    install = [ln for ln in log.splitlines() if ln.startswith("apt-get install")]
    assert len(install) == 1 and install[0].split()[-1] == "python3-venv", log
    assert log.splitlines()[-1] == "venv .venv", log    # made after python3-venv was installed


def test_nothing_is_installed_where_venv_works(tmp_path):
    r, log = _run(tmp_path, venv_works=True)
    assert r.returncode == 0 and "setup: done" in r.stdout, r.stdout + r.stderr
    assert "apt-get" not in log and "venv .venv" in log, log
