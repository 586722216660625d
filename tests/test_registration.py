"""The package's envs are reachable from gymnasium the ways a user expects (fresh interpreters)."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize("code", [
    # gymnasium 1.x has no plugin entry point: importing the package registers its envs ...
    "import gymnasium as gym, torchrl_lamo; print(gym.make('torchrl_lamo/Reacher2d-v0').spec.id)",
    # ... and gymnasium's own "module:id" form imports it for the user.
    "import gymnasium as gym; print(gym.make('torchrl_lamo.envs:torchrl_lamo/Reacher2d-v0').spec.id)",
])
def test_gym_make_reacher2d_in_a_fresh_interpreter(code):
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("torchrl_lamo/Reacher2d-v0")


def test_import_registers_without_torch():
    code = "import sys, torchrl_lamo, gymnasium; from gymnasium.envs.registration import registry; " \
           "print('torchrl_lamo/Kitchen-v1' in registry, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["True", "False"], out.stderr[-2000:]
