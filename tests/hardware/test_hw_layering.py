"""The robot adapter's layering: `symmgrid_mjx.hardware` imports only the robot model (`symmgrid_mjx.robot`),
the policy (`symmgrid_mjx.policy`, with its networks and checkpoint I/O), the learned reward
(`symmgrid_mjx.reward`: the classifier call and its files) and `symmgrid_mjx.fileio`; never
the simulator (envs, MuJoCo, MJX, Warp, brax), the learner (training, buffer, symmetry) or the fake robot.
The client alone loads no JAX."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import symmgrid_mjx.hardware

HW_DIR = Path(symmgrid_mjx.hardware.__file__).parent
ALLOWED = ("symmgrid_mjx.hardware", "symmgrid_mjx.robot", "symmgrid_mjx.policy", "symmgrid_mjx.reward",
           "symmgrid_mjx.fileio", "symmgrid_mjx.argparsing")
FORBIDDEN_EXTERNAL = ("mujoco", "warp", "brax")

# Installed on sys.meta_path before anything else is imported: importing a blocked module (or a
# submodule of one) raises ImportError, naming it.
BLOCKER = """
import importlib.abc, json, sys

BLOCKED = ("mujoco.mjx", "warp", "brax")


class _Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + ".") for b in BLOCKED):
            raise ImportError(f"{name} is blocked by the layering test")
        return None


sys.meta_path.insert(0, _Blocker())
"""


def _run(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", BLOCKER + code], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-1500:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_hardware_imports_without_mjx_warp_brax_or_the_simulator() -> None:
    got = _run("""
import symmgrid_mjx.hardware, symmgrid_mjx.hardware.client, symmgrid_mjx.hardware.cameras
import symmgrid_mjx.hardware.real_env, symmgrid_mjx.hardware.deploy, symmgrid_mjx.hardware.collect
# deploy imports the policy only inside main_deploy (after its argument checks); load it too, as a
# deployment does. (symmgrid_mjx.policy -> symmgrid_mjx.checkpoint, agents.networks: JAX, flax, orbax.)
import symmgrid_mjx.policy
mods = sorted(m for m in sys.modules if m.startswith("symmgrid_mjx."))
print(json.dumps({"mods": mods, "mujoco": "mujoco" in sys.modules}))
""")
    assert not got["mujoco"]  # not even MuJoCo's C bindings
    bad = ("envs", "training", "buffer", "symmetry", "render", "fake_robot")
    leaked = [m for m in got["mods"] if m.split(".")[1] in bad]
    assert leaked == [], leaked


def test_client_loads_no_jax() -> None:
    got = _run("""
import symmgrid_mjx.hardware.client
print(json.dumps(sorted(m for m in ("jax", "flax", "mujoco", "cv2", "symmgrid_mjx.robot.controller")
                        if m in sys.modules)))
""")
    assert got == []


def _imports(path: Path) -> list[tuple[int, str]]:
    """Every module an `import`/`from ... import` in `path` names, at any depth (lazy imports too)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return out


def test_hardware_sources_import_only_allowed_packages() -> None:
    """Also the imports inside functions, which importing the modules does not run."""
    files = sorted(HW_DIR.glob("*.py"))
    assert {f.name for f in files} >= {"client.py", "real_env.py", "cameras.py", "deploy.py"}
    bad = []
    for f in files:
        for line, mod in _imports(f):
            top = mod.split(".")[0]
            own = mod.startswith("symmgrid_mjx.") and not mod.startswith(ALLOWED)
            if own or top in FORBIDDEN_EXTERNAL:
                bad.append(f"{f.name}:{line}: {mod}")
    assert bad == [], bad
