"""gsctl: Grasp & Slide deep Q-learning for pick-and-place in clutter.

The Python API (docs/api.md):
    load_policy(path=None)   the shipped (or a given) checkpoint as a greedy policy;
    make_env(preset, ...)    the work cell as a gymnasium environment;
    evaluate(...)            the summary rows of a greedy evaluation, as `gsctl eval`.

Importing gsctl registers the gymnasium ids `gsctl/GraspSlide-v0` and
`gsctl/GraspSlide-<density>-v0`; it imports neither torch nor pybullet: the API's
functions import them when first called.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from gsctl.sim.gym_env import register_envs as _register_envs

__version__ = "0.2.0"

__all__ = ["GreedyPolicy", "__version__", "evaluate", "load_policy", "make_env"]

_API = ("GreedyPolicy", "evaluate", "load_policy", "make_env")

if TYPE_CHECKING:
    from gsctl.api import GreedyPolicy, evaluate, load_policy, make_env


def __getattr__(name: str) -> Any:
    """The API's names, imported on first use (gsctl.api pulls in torch and the cell)."""
    if name in _API:
        from gsctl import api

        return getattr(api, name)
    raise AttributeError(f"module 'gsctl' has no attribute {name!r}")


_register_envs()
