"""Novel objects and object sets without PyBullet: the scaling and grasp-fit rule, reading
URDF and OBJ sources, the prepared files in the cache, the registry of sets, their draws
and the categories they give evaluations. (tests/test_novel_scenes.py settles them in the
work cell.)"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gsctl.core.config import (
    BLOCKS,
    DENSITIES,
    NOVEL_SETS,
    OBJECT_SETS,
    ConfigError,
    clutter_category,
    clutter_of,
)
from gsctl.core.presets import lite
from gsctl.core.settings import parse_setting
from gsctl.scenes import novel_objects, object_fit
from gsctl.scenes.mesh_geometry import MeshError, load_mesh
from gsctl.scenes.novel_objects import NovelObject, file_object, read_obj_parts, read_source
from gsctl.scenes.object_fit import GraspFitError, fit_scale, rest_poses
from gsctl.scenes.object_sets import (
    BUILDERS,
    RANDOM_TEST,
    RANDOM_TRAINING,
    UNUSABLE_RANDOM,
    BlockSet,
    CatalogueSet,
    MixedSet,
    ObjectSetError,
    catalogue_object,
    object_set,
)
from gsctl.scenes.scenario_files import ScenarioError, load_scenario
from gsctl.scenes.scenarios import random_clutter
from gsctl.scenes.shape_geometry import MESH, SHAPE_NAMES, ObjectSpec, rotation_matrix


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch) -> Path:
    """Every prepared file goes into this test's own cache folder."""
    root = tmp_path / "cache"
    monkeypatch.setenv(novel_objects.CACHE_ENV, str(root))
    return root


def box(size: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    return novel_objects._box(np.asarray(size, dtype=float))


def write_obj(path: Path, parts: list[tuple[np.ndarray, np.ndarray]]) -> Path:
    path.write_text(novel_objects._obj_text(parts, objects=len(parts) > 1))
    return path


# --------------------------------------------------------------------------- the fit rule


def test_a_box_rests_on_each_face_and_is_scaled_to_the_blocks_width():
    vertices, faces = box((0.2, 0.1, 0.05))
    fit = fit_scale(vertices, faces, "box")
    assert fit.scale == pytest.approx(0.5)  # the middle side, 100 mm, becomes 50 mm
    assert fit.extents == pytest.approx((0.1, 0.05, 0.025))
    poses = sorted(fit.poses, key=lambda pose: pose.height)
    assert [pose.height for pose in poses] == pytest.approx([0.025, 0.05, 0.1])
    # On its broad face the jaws close across its 50 mm side; on its end across 25 mm.
    assert [pose.width for pose in poses] == pytest.approx([0.05, 0.025, 0.025], abs=1e-6)
    assert fit.grasp_width == pytest.approx(0.05, abs=1e-6)


def test_the_fit_does_not_depend_on_the_mesh_orientation():
    vertices, faces = box((0.09, 0.06, 0.03))
    turned = vertices @ rotation_matrix(31.0, -57.0, 12.0).T
    a, b = fit_scale(vertices, faces, "a"), fit_scale(turned, faces, "b")
    assert a.scale == pytest.approx(b.scale)
    assert a.extents == pytest.approx(b.extents, abs=1e-6)


def test_the_longest_side_is_capped_and_a_thin_one_raised():
    vertices, faces = box((0.3, 0.05, 0.05))  # 50 mm middle, but 300 mm long
    assert fit_scale(vertices, faces, "rod").extents[0] == pytest.approx(object_fit.MAX_LONGEST_M)
    vertices, faces = box((0.04, 0.04, 0.01))  # a tile: 10 mm thin at 40 mm
    fit = fit_scale(vertices, faces, "tile")
    assert fit.extents[2] == pytest.approx(object_fit.MIN_THINNEST_M)
    assert fit.extents[0] <= object_fit.MAX_LONGEST_M


def test_a_mesh_too_flat_for_its_length_is_refused_naming_it():
    vertices, faces = box((0.06, 0.06, 0.001))
    with pytest.raises(GraspFitError, match=r"^plate\.obj: no scale fits a top-down grasp"):
        fit_scale(vertices, faces, "plate.obj")


def test_a_sphere_becomes_a_ball_the_jaws_close_around():
    vertices, faces = novel_objects._sphere(0.5)
    fit = fit_scale(vertices, faces, "ball")
    assert max(fit.extents) == pytest.approx(object_fit.TARGET_MIDDLE_M, rel=0.02)
    assert fit.grasp_width <= object_fit.MAX_GRASP_WIDTH_M < 0.11
    assert all(
        p.height >= object_fit.MIN_THINNEST_M for p in rest_poses(vertices * fit.scale, faces)
    )


def test_the_grasp_limit_leaves_the_fingers_room_in_the_jaws():
    assert pytest.approx(0.08) == object_fit.MAX_GRASP_WIDTH_M
    assert lite().sim.min_grasp_height < object_fit.MIN_THINNEST_M


# --------------------------------------------------------------------- sources and files


def test_obj_objects_are_read_as_parts_with_their_own_vertices(tmp_path):
    a, b = box((0.02, 0.02, 0.02)), box((0.01, 0.03, 0.01))
    parts = read_obj_parts(write_obj(tmp_path / "two.obj", [a, (b[0] + 0.05, b[1])]))
    assert len(parts) == 2
    assert [len(v) for v, _ in parts] == [8, 8] and parts[1][0][:, 0].min() > 0.04
    (tmp_path / "nan.obj").write_text("v nan nan nan\nv 0 0 1\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(MeshError, match=r"nan\.obj: line 1: a vertex needs three finite"):
        read_obj_parts(tmp_path / "nan.obj")


def test_a_urdf_gives_its_visual_mesh_scaled_and_turned_and_its_collision_box(tmp_path):
    write_obj(tmp_path / "slab.obj", [box((2.0, 1.0, 0.5))])
    (tmp_path / "slab.urdf").write_text(
        '<robot name="slab"><link name="base"><visual><origin rpy="1.5707963267948966 0 0"/>'
        '<geometry><mesh filename="slab.obj" scale="0.1 0.1 0.1"/></geometry></visual>'
        '<collision><geometry><box size="0.2 0.05 0.1"/></geometry></collision>'
        "</link></robot>"
    )
    visual, collision, read = read_source(tmp_path / "slab.urdf")
    extent = np.ptp(visual[0][0], axis=0)
    assert extent == pytest.approx([0.2, 0.05, 0.1])  # the roll turned y into z
    assert np.ptp(collision[0][0], axis=0) == pytest.approx([0.2, 0.05, 0.1])
    assert read == [tmp_path / "slab.urdf", tmp_path / "slab.obj"]


def test_a_prepared_object_is_the_fitted_mesh_and_its_collision_parts(tmp_path, cache):
    source = write_obj(tmp_path / "l.obj", [box((0.2, 0.04, 0.04)), box((0.04, 0.2, 0.04))])
    # (the two boxes cross at the origin)
    obj = file_object(source)
    mesh = Path(obj.prepare())
    assert mesh.is_relative_to(cache) and mesh.name == "l.obj"
    parts = mesh.with_name("l_vhacd.obj").read_text()
    assert parts.count("\no ") + parts.startswith("o ") == 2  # one convex part per box
    # A flat cross: raised to the least thickness, and still short enough.
    extent = np.ptp(load_mesh(mesh).vertices, axis=0)
    assert extent[2] == pytest.approx(object_fit.MIN_THINNEST_M)
    assert max(extent) <= object_fit.MAX_LONGEST_M
    record = json.loads(mesh.with_name("source.json").read_text())
    assert record["scale"] == pytest.approx(obj.fit().scale)
    assert record["max_grasp_width_m"] == object_fit.MAX_GRASP_WIDTH_M


def test_prepared_files_are_made_once_and_again_for_a_changed_source(tmp_path):
    source = write_obj(tmp_path / "cube.obj", [box((0.1, 0.1, 0.1))])
    mesh = Path(file_object(source).prepare())
    made = mesh.stat().st_mtime_ns
    novel_objects._prepared.cache_clear()  # as a new process would
    assert Path(file_object(source).prepare()) == mesh and mesh.stat().st_mtime_ns == made
    write_obj(source, [box((0.1, 0.1, 0.06))])
    novel_objects._prepared.cache_clear()
    file_object(source).prepare()
    assert np.ptp(load_mesh(mesh).vertices, axis=0)[2] < 0.049


def test_an_unreadable_or_unfitting_source_writes_nothing(tmp_path, cache):
    with pytest.raises(MeshError, match="cannot read"):
        file_object(tmp_path / "none.urdf").prepare()
    flat = write_obj(tmp_path / "flat.obj", [box((0.06, 0.06, 0.001))])
    with pytest.raises(GraspFitError):
        file_object(flat).prepare()
    assert not cache.exists()


# ---------------------------------------------------------------------------- the sets


def test_the_registry_holds_every_configured_set_and_refuses_others():
    assert tuple(BUILDERS) == OBJECT_SETS and set(NOVEL_SETS) < set(OBJECT_SETS)
    with pytest.raises(ObjectSetError, match="unknown object set 'plastic'; expected one of"):
        object_set("plastic")
    assert parse_setting("sim.object_set=daily") == ("sim", "object_set", "daily")
    with pytest.raises(ConfigError, match="expected one of blocks, random, daily, mixed"):
        parse_setting("sim.object_set=plastic")


def test_the_random_splits_are_disjoint_and_only_training_objects_are_left_out():
    assert set(RANDOM_TEST).isdisjoint(RANDOM_TRAINING)
    assert set(RANDOM_TEST) | set(RANDOM_TRAINING) == set(range(1000))
    assert set(UNUSABLE_RANDOM) <= set(RANDOM_TRAINING)
    assert object_set("random").members() == tuple(f"random/{i}" for i in RANDOM_TEST)
    mixed = object_set("mixed").members()
    assert len(mixed) == len(SHAPE_NAMES) + 900 - len(UNUSABLE_RANDOM)
    assert not set(mixed) & set(object_set("random").members())


def test_blocks_draw_as_random_clutter_always_has():
    rng, again = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(20):
        spec = BlockSet().draw(rng)
        assert spec.shape == SHAPE_NAMES[int(again.integers(len(SHAPE_NAMES)))]
        assert spec.yaw == float(again.uniform(0.0, 360.0))
        assert (spec.roll, spec.pitch, spec.mesh) == (0.0, 0.0, "")


def test_a_catalogue_set_drops_its_objects_at_three_uniform_angles(tmp_path):
    objects = [file_object(write_obj(tmp_path / f"{k}.obj", [box((0.05, 0.04, 0.03 + k / 100))]))
               for k in range(3)]  # fmt: skip
    chosen = CatalogueSet("files", objects)
    specs = [chosen.draw(np.random.default_rng(s)) for s in range(30)]
    assert {Path(s.mesh).name for s in specs} == {"0.obj", "1.obj", "2.obj"}
    assert all(s.shape == MESH and 0 <= s.roll < 360 and 0 <= s.pitch < 360 for s in specs)
    assert specs[4] == chosen.draw(np.random.default_rng(4))


def test_mixed_takes_each_object_from_one_set_by_a_fair_coin():
    class Marked(BlockSet):
        def __init__(self, mark: str) -> None:
            self.mark = mark

        def draw(self, rng: np.random.Generator) -> ObjectSpec:
            return ObjectSpec(self.mark, (0.0, 0.0, 0.0))

    mixed = MixedSet("m", Marked("cube"), Marked("plank"), 0.5)
    rng = np.random.default_rng(3)
    shapes = [mixed.draw(rng).shape for _ in range(2000)]
    assert shapes.count("cube") / len(shapes) == pytest.approx(0.5, abs=0.04)


def test_catalogue_names_resolve_and_unknown_ones_are_refused():
    assert catalogue_object("random/903").source.name == "903.urdf"
    assert catalogue_object("daily/mug").source.name == "mug.urdf"
    for name in ("random/1000", "daily/spoon", "blocks/cube", "mug"):
        with pytest.raises(ObjectSetError, match=f"unknown object '{name}'"):
            catalogue_object(name)


def test_a_household_object_fits_the_jaws_at_the_blocks_size():
    fit = catalogue_object("daily/jenga").fit()
    assert fit.extents == pytest.approx((0.10, 0.1 / 3, 0.02))
    assert fit.grasp_width <= object_fit.MAX_GRASP_WIDTH_M
    with pytest.raises(GraspFitError, match="domino.urdf: no scale fits"):
        catalogue_object("daily/domino").fit()


def test_random_clutter_of_a_set_places_what_it_draws(tmp_path):
    config = lite()
    objects = [file_object(write_obj(tmp_path / "c.obj", [box((0.05, 0.05, 0.05))]))]
    specs = random_clutter(np.random.default_rng(2), 5, config.workspace, config.sim,
                           CatalogueSet("one", objects))  # fmt: skip
    assert len(specs) == 5 and all(s.shape == MESH and s.color is not None for s in specs)
    assert all(abs(s.position[0]) < config.workspace.half for s in specs)
    default = random_clutter(np.random.default_rng(2), 5, config.workspace, config.sim)
    blocks = random_clutter(np.random.default_rng(2), 5, config.workspace, config.sim,
                            object_set(BLOCKS))  # fmt: skip
    assert default == blocks


# ------------------------------------------------------------------- scenario files


def write_scenario(path: Path, **keys: str) -> Path:
    lines = ['name = "novel"', "[[objects]]", *(f'{k} = "{v}"' for k, v in keys.items()),
             "position = [0.0, 0.0]"]  # fmt: skip
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_scenario_names_a_novel_object_by_catalogue_name_or_file(tmp_path):
    scene = load_scenario(write_scenario(tmp_path / "a.toml", shape="object", object="daily/jenga"))
    (spec,) = scene.objects
    assert spec.shape == MESH and Path(spec.mesh).name == "jenga.obj"
    write_obj(tmp_path / "part.obj", [box((0.05, 0.02, 0.02))])
    scene = load_scenario(write_scenario(tmp_path / "b.toml", shape="object", object="part.obj"))
    assert Path(scene.objects[0].mesh).name == "part.obj"


@pytest.mark.parametrize(
    "keys, message",
    [
        ({"shape": "object"}, r"\(object\): missing required key 'object'"),
        ({"shape": "object", "object": "daily/spoon"}, r"\(object daily/spoon\): unknown object"),
        ({"shape": "cube", "object": "daily/mug"}, r"'object' is only for shape = \"object\""),
        ({"shape": "object", "object": "x.obj", "mesh": "x.obj"}, r"'mesh' is only for"),
        ({"shape": "object", "object": "none.urdf"}, r"none\.urdf: cannot read the file"),
    ],
)
def test_a_bad_novel_object_in_a_scenario_names_the_file_and_object(tmp_path, keys, message):
    path = write_scenario(tmp_path / "bad.toml", **keys)
    with pytest.raises(ScenarioError, match=rf"bad\.toml: object 1 .*{message}"):
        load_scenario(path)


# --------------------------------------------------------------------------- categories


def test_clutter_categories_name_their_object_set():
    for name in OBJECT_SETS:
        for density in DENSITIES:
            category = clutter_category(name, density)
            assert clutter_of(category) == (name, density)
    assert clutter_category(BLOCKS, "min") == "min" and clutter_of("random-min") == (
        "random",
        "min",
    )
    assert clutter_of("complicated") is None and clutter_of("blocks-min") is None


def test_test_novel_plans_each_set_after_the_other_with_seeds_of_their_own(monkeypatch):
    from gsctl.eval.evaluation import EvaluationError, plan_jobs, plan_novel

    checked = []
    monkeypatch.setattr(CatalogueSet, "check", lambda self: checked.append(self.name))
    jobs, categories = plan_novel(["random", "daily"], 2, 1000)
    assert categories == [f"{s}-{d}" for s in ("random", "daily") for d in DENSITIES]
    assert [j.category for j in jobs][::2] == categories and checked == ["random", "daily"]
    assert jobs == plan_jobs(categories, [], 2, 1000)  # the same episodes for every policy
    assert len({j.seed for j in jobs}) == len(jobs)
    with pytest.raises(EvaluationError, match="--object-set: expected one of .*got 'plastic'"):
        plan_novel(["random", "plastic"], 1, 0)


def test_an_evaluation_measures_blocks_unless_asked(tmp_path):
    from gsctl.eval.evaluation import plan_evaluation, policy_spec

    spec = policy_spec("heuristic", None, "smoke", settings=["sim.object_set=mixed"])
    assert spec.config.sim.object_set == "mixed"
    assert policy_spec("heuristic", None, "smoke").config.sim.object_set == BLOCKS
    assert policy_spec("random", None, "smoke", object_set="daily").config.sim.object_set == "daily"
    with pytest.raises(ConfigError, match="--object-set: expected one of"):
        policy_spec("random", None, "smoke", object_set="glass")
    _, categories = plan_evaluation(["min", "packed"], [], 1, 0, BLOCKS)
    assert categories == ["min", "packed"]


def test_each_object_of_a_set_is_drawn_at_its_own_uniform_rate(tmp_path):
    objects = [file_object(write_obj(tmp_path / f"{k}.obj", [box((0.05, 0.04, 0.03))]))
               for k in range(4)]  # fmt: skip
    chosen = CatalogueSet("four", objects)
    rng = np.random.default_rng(0)
    names = [Path(chosen.draw(rng).mesh).name for _ in range(800)]
    assert all(math.isclose(names.count(f"{k}.obj") / 800, 0.25, abs_tol=0.06) for k in range(4))
    assert isinstance(objects[0], NovelObject)
