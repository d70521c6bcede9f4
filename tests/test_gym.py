"""Gymnasium: the ids `import gsctl` registers, their arguments, spaces and checker."""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gsctl
from gsctl.core.actions import GRASP, Action
from gsctl.core.config import EVAL_DENSITIES, PRESETS
from gsctl.core.errors import GsctlError
from gsctl.sim.gym_env import DENSITY_IDS, ENTRY_POINT, ENV_ID

# A fresh interpreter: what `import gsctl` registers and loads.
PROBE = """
import json, sys
import gsctl
from gymnasium.envs.registration import registry
ids = sorted(k for k in registry if k.startswith("gsctl/"))
print(json.dumps({"ids": ids, "entry": registry["gsctl/GraspSlide-v0"].entry_point,
                  "torch": "torch" in sys.modules, "pybullet": "pybullet" in sys.modules}))
"""


def test_import_gsctl_registers_the_ids_without_torch_or_pybullet():
    done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["ids"] == sorted([ENV_ID, *DENSITY_IDS.values()])
    assert set(DENSITY_IDS) == set(EVAL_DENSITIES)
    assert report["entry"] == ENTRY_POINT
    assert not report["torch"] and not report["pybullet"]


def test_density_ids_carry_their_density():
    assert gymnasium.spec("gsctl/GraspSlide-min-v0").kwargs == {"density": "min"}
    assert gymnasium.spec(ENV_ID).kwargs == {}


@pytest.mark.parametrize(
    ("kwargs", "needles"),
    [
        ({"preset": "huge"}, ["preset", "'huge'", *PRESETS]),
        ({"preset": "smoke", "density": "dense"}, ["density", "'dense'", *EVAL_DENSITIES]),
        ({"density": "min", "objects": 3}, ["density and objects", "at most one"]),
        ({"objects": 0}, ["objects", "at least 1"]),
        ({"scenario": "no/such/scene.toml"}, ["scenario", "no/such/scene.toml"]),
        ({"feed": "chute"}, ["feed", "drop", "belt"]),
    ],
)
def test_bad_arguments_to_make_are_gsctl_errors_naming_them(kwargs, needles):
    with pytest.raises(GsctlError) as caught:
        gymnasium.make(ENV_ID, **kwargs)
    message = str(caught.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message, message


def test_the_package_exports_its_api():
    assert {"load_policy", "make_env", "evaluate", "GreedyPolicy"} <= set(gsctl.__all__)
    assert callable(gsctl.make_env) and callable(gsctl.load_policy)
    with pytest.raises(AttributeError):
        gsctl.no_such_name  # noqa: B018


@pytest.mark.slow
def test_check_env_passes_on_the_smoke_preset():
    env = gymnasium.make(ENV_ID, preset="smoke", density="min")
    try:
        check_env(env.unwrapped)
    finally:
        env.close()


@pytest.mark.slow
def test_random_steps_through_make_with_arrays_and_actions():
    env = gymnasium.make("gsctl/GraspSlide-min-v0", preset="smoke")
    try:
        n = 32  # the smoke preset's heightmap side
        assert env.observation_space["color"].shape == (n, n, 3)
        assert env.observation_space["color"].dtype == np.uint8
        assert env.observation_space["height"].shape == (n, n)
        assert env.observation_space["height"].dtype == np.float32
        assert list(env.action_space.nvec) == [3, 4, n, n]
        obs, info = env.reset(seed=3)
        assert 6 <= info["objects"] <= 10  # the density reached the scene
        assert obs in env.observation_space
        env.action_space.seed(0)
        for _ in range(2):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert obs in env.observation_space and reward in (0.0, 0.5, 0.8, 1.0)
        # The environment's own Action still goes in, and reset options still pick a scene.
        env.step(Action(GRASP, 0, n // 2, n // 2))
        _, info = env.reset(seed=3, options={"objects": 2})
        assert info["objects"] == 2
    finally:
        env.close()


@pytest.mark.slow
def test_the_module_prefixed_id_imports_gsctl_itself():
    code = (
        "import gymnasium; env = gymnasium.make('gsctl:gsctl/GraspSlide-v0', preset='smoke', "
        "objects=2); print(env.reset(seed=0)[1]['objects']); env.close()"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "2"
