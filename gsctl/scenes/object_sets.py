"""Object sets: what random clutter is made of, one small class per set behind a registry.

A set draws one object at a time from a scene's random stream (`ObjectSet.draw`);
`gsctl.scenes.scenarios.random_clutter` places what it draws. The sets (names in
gsctl.core.config.OBJECT_SETS, chosen by `sim.object_set`):

- `blocks`: the paper's 10 shapes, each uniformly likely, at a uniform yaw (the default,
  drawn exactly as before there were sets);
- `random`: the test split of pybullet_data's procedural objects, random_urdfs/900..999;
- `daily`: household meshes of pybullet_data: a mug, a rubber duck, a teddy bear, a
  soccer ball, a Lego brick and a Jenga block (its domino is too flat to be grasped at
  the blocks' size, `gsctl.scenes.object_fit`);
- `mixed`: for training, half blocks and half procedural objects of the training split
  (random_urdfs/000..899 less UNUSABLE_RANDOM), a fair coin per object.

A novel object is dropped at three uniform angles (roll, pitch and yaw in [0, 360)
degrees), as VPG drops its meshes, and comes to rest as it falls. Its files are made
once into the cache (gsctl.scenes.novel_objects). `catalogue_object` names any of them
for a scenario file: `random/NNN` (000..999) or `daily/NAME`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from gsctl.core.config import BLOCKS, OBJECT_SETS
from gsctl.core.errors import GsctlError
from gsctl.scenes.novel_objects import NovelObject, pybullet_data_root
from gsctl.scenes.shape_geometry import MESH, SHAPE_NAMES, ObjectSpec

RANDOM_TEST = range(900, 1000)
"""Procedural objects of the `random` test set (pybullet_data/random_urdfs/NNN)."""
RANDOM_TRAINING = range(0, 900)
"""Procedural objects kept for training (`mixed`); none is ever a test object."""
UNUSABLE_RANDOM: tuple[int, ...] = (167, 168, 178, 292, 295, 297, 350, 479, 507, 578, 602, 824)
"""Training-split objects left out of `mixed`: 168's mesh has no coordinates (NaN), the
others are too flat for their length to be grasped at any scale (object_fit). Every test
object fits."""
DAILY_SOURCES: dict[str, str] = {
    "mug": "objects/mug.urdf",
    "duck": "duck_vhacd.urdf",
    "teddy": "teddy_vhacd.urdf",
    "soccerball": "soccerball.urdf",
    "lego": "lego/lego.urdf",
    "jenga": "jenga/jenga.urdf",
}
"""The `daily` set: name -> its URDF under pybullet_data."""
REFUSED_DAILY: dict[str, str] = {"domino": "domino/domino.urdf"}
"""Household objects of pybullet_data that no scale makes graspable: named, then refused."""
MIXED_BLOCK_SHARE = 0.5
"""Chance that an object of `mixed` is a block (else a training-split procedural object)."""


class ObjectSetError(GsctlError):
    """An unknown object set or catalogue name; the message names it."""


class ObjectSet(Protocol):
    """What a clutter's objects are drawn from."""

    name: str
    """The set's name (gsctl.core.config.OBJECT_SETS)."""

    def draw(self, rng: np.random.Generator) -> ObjectSpec:
        """One object at the workspace origin, oriented, without a colour.

        Raises:
            MeshError: its mesh cannot be read or fitted.
        """
        ...

    def members(self) -> tuple[str, ...]:
        """The names of the objects it draws from."""
        ...

    def check(self) -> None:
        """Prepare every object, so a bad one stops a command before any episode.

        Raises:
            MeshError: an object's mesh cannot be read or fitted.
        """
        ...


class BlockSet:
    """The paper's 10 shapes, uniformly, each at a uniform yaw and upright."""

    name = BLOCKS

    def draw(self, rng: np.random.Generator) -> ObjectSpec:
        """A shape, then its yaw: the two draws random clutter has always made."""
        shape = SHAPE_NAMES[int(rng.integers(len(SHAPE_NAMES)))]
        yaw = float(rng.uniform(0.0, 360.0))
        return ObjectSpec(shape=shape, position=(0.0, 0.0, 0.0), yaw=yaw)

    def members(self) -> tuple[str, ...]:
        """The 10 shape names."""
        return SHAPE_NAMES

    def check(self) -> None:
        """Nothing to prepare."""


class CatalogueSet:
    """Novel objects, uniformly, each dropped at uniform roll, pitch and yaw."""

    def __init__(self, name: str, objects: Sequence[NovelObject]) -> None:
        self.name = name
        self.objects = tuple(objects)

    def draw(self, rng: np.random.Generator) -> ObjectSpec:
        """An object, then its three angles."""
        chosen = self.objects[int(rng.integers(len(self.objects)))]
        roll, pitch, yaw = (float(a) for a in rng.uniform(0.0, 360.0, size=3))
        return ObjectSpec(shape=MESH, position=(0.0, 0.0, 0.0), yaw=yaw, roll=roll,
                          pitch=pitch, mesh=chosen.prepare())  # fmt: skip

    def members(self) -> tuple[str, ...]:
        """The objects' catalogue names."""
        return tuple(obj.name for obj in self.objects)

    def check(self) -> None:
        """Prepare every object (files made once, into the cache)."""
        for obj in self.objects:
            obj.prepare()


class MixedSet:
    """Each object from one of two sets, by a biased coin from the scene's stream."""

    def __init__(self, name: str, first: ObjectSet, second: ObjectSet, share: float) -> None:
        self.name = name
        self.first, self.second, self.share = first, second, share

    def draw(self, rng: np.random.Generator) -> ObjectSpec:
        """The coin (`share`: the first set), then that set's draws."""
        return (self.first if rng.random() < self.share else self.second).draw(rng)

    def members(self) -> tuple[str, ...]:
        """Both sets' members."""
        return (*self.first.members(), *self.second.members())

    def check(self) -> None:
        """Both sets' checks."""
        self.first.check()
        self.second.check()


def random_object(index: int) -> NovelObject:
    """Procedural object NNN of pybullet_data (random_urdfs/NNN/NNN.urdf)."""
    name = f"{index:03d}"
    source = pybullet_data_root() / "random_urdfs" / name / f"{name}.urdf"
    return NovelObject(name=f"random/{name}", source=source, folder=f"random/{name}")


def daily_object(name: str) -> NovelObject:
    """Household object `name` of DAILY_SOURCES or REFUSED_DAILY."""
    relative = {**DAILY_SOURCES, **REFUSED_DAILY}[name]
    source = pybullet_data_root() / relative
    return NovelObject(name=f"daily/{name}", source=source, folder=f"daily/{name}")


def catalogue_object(name: str) -> NovelObject:
    """The novel object a scenario file names: `random/NNN` (000..999) or `daily/NAME`.

    Raises:
        ObjectSetError: no such object.
    """
    group, _, item = name.partition("/")
    if group == "random" and len(item) == 3 and item.isdigit():
        return random_object(int(item))
    if group == "daily" and item in {**DAILY_SOURCES, **REFUSED_DAILY}:
        return daily_object(item)
    daily = ", ".join(f"daily/{n}" for n in DAILY_SOURCES)
    raise ObjectSetError(f"unknown object {name!r}; expected random/000 to random/999, {daily}")


def _random_training() -> CatalogueSet:
    usable = [i for i in RANDOM_TRAINING if i not in UNUSABLE_RANDOM]
    return CatalogueSet("random-training", [random_object(i) for i in usable])


BUILDERS: dict[str, Callable[[], ObjectSet]] = {
    BLOCKS: BlockSet,
    "random": lambda: CatalogueSet("random", [random_object(i) for i in RANDOM_TEST]),
    "daily": lambda: CatalogueSet("daily", [daily_object(n) for n in DAILY_SOURCES]),
    "mixed": lambda: MixedSet("mixed", BlockSet(), _random_training(), MIXED_BLOCK_SHARE),
}
"""The registry: set name -> how it is built (the names are gsctl.core.config.OBJECT_SETS)."""


@functools.cache
def object_set(name: str) -> ObjectSet:
    """The object set called `name`.

    Raises:
        ObjectSetError: no such set.
    """
    if name not in BUILDERS:
        raise ObjectSetError(
            f"unknown object set {name!r}; expected one of {', '.join(OBJECT_SETS)}"
        )
    return BUILDERS[name]()
