"""VPG's benchmark: mesh objects, the test-case importer, its frames, the vpg categories."""

from __future__ import annotations

import csv
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from gsctl.core.config import (
    COMPLICATED,
    EVAL_DENSITIES,
    VPG_HARD,
    VPG_OBJECTS,
    VPG_RANDOM,
    SimConfig,
    WorkspaceConfig,
)
from gsctl.core.errors import GsctlError
from gsctl.core.presets import preset
from gsctl.eval.evaluation import plan_evaluation
from gsctl.scenes.mesh_geometry import MeshError, decomposition_path, load_mesh
from gsctl.scenes.scenarios import (
    VPG_PALETTE,
    ScenarioError,
    load_scenario,
    scenario_set_files,
    vpg_clutter,
    vpg_meshes,
)
from gsctl.scenes.shape_geometry import (
    DENSITY_KG_M3,
    MESH,
    ObjectSpec,
    object_corners,
    object_size,
    rotation_matrix,
)
from gsctl.scenes.vpg import (
    REST_GAP_M,
    SHAPE_FRAMES,
    VpgImportError,
    convert_case,
    import_cases,
    parse_case,
    scenario_text,
    vpg_rotation,
)

ROOT = Path(__file__).resolve().parent.parent
VPG = ROOT / "scenarios" / "vpg"
CASES = VPG / "test-cases"
BLOCKS = VPG / "blocks"
WS = WorkspaceConfig()

CUBE_OBJ = """# a 1 cm cube
v -0.005 -0.005 -0.005
v 0.005 -0.005 -0.005
v 0.005 0.005 -0.005
v -0.005 0.005 -0.005
v -0.005 -0.005 0.005
v 0.005 -0.005 0.005
v 0.005 0.005 0.005
v -0.005 0.005 0.005
f 1 3 2
f 1 4 3
f 5 6 7
f 5 7 8
f 1 2 6
f 1 6 5
f 2 3 7
f 2 7 6
f 3 4 8
f 3 8 7
f 4 1 5
f 4 5 8
"""


def _by_line(case, line: int) -> ObjectSpec:
    return case.objects[case.lines.index(line)]


def _axis(spec: ObjectSpec, file_axis) -> np.ndarray:
    """Where a direction of the mesh file points in the workspace."""
    return rotation_matrix(spec.roll, spec.pitch, spec.yaw) @ np.asarray(file_axis, dtype=float)


# ---------------------------------------------------------------- frames and conversion


def test_case_00_converts_to_the_hand_computed_poses():
    case, used = convert_case(CASES / "test-10-obj-00.txt", BLOCKS)
    assert case.lines == (2, 3, 5, 6)
    # Lines 1, 4, 7, 8, 9, 10 lie outside VPG's workspace (x < -0.724, |y| > 0.224 or z < 0).
    assert len(case.notes) == 6
    assert any("line 8 (6.obj" in note and "-726.582" in note for note in case.notes)
    assert sorted(used) == ["1.obj", "4.obj", "8.obj"]
    # Line 2, the cube 4.obj at VPG (-0.6397874, 0.1227664, 0.0259882): its footprint centre
    # is its centre, moved by +0.5 m in x: (-0.1397874, 0.1227664); its lowest point,
    # 0.0259882 - 0.0251 (half its side) = 0.9 mm, less VPG's 1 mm gap, is on the belt.
    cube = _by_line(case, 2)
    assert cube.position == pytest.approx((-0.1398, 0.1228, 0.0), abs=1e-4)
    # Line 3, the cylinder 8.obj at VPG (-0.5038856, -0.0167434, 0.0259990): 5 cm tall, so
    # it stands (0.0259990 - 0.025 = 1 mm up) with its axis (the file's z) vertical.
    cylinder = _by_line(case, 3)
    assert cylinder.position == pytest.approx((-0.0039, -0.0167, 0.0), abs=1e-4)
    assert abs(_axis(cylinder, (0, 0, 1))[2]) == pytest.approx(1.0, abs=1e-6)
    # Lines 5 and 6, the arches 1.obj at VPG (-0.5159068, 0.0076981) and (-0.4925853,
    # -0.0388809), 5 cm high: each lies on its side (the file's y vertical) at
    # (-0.0159068, 0.0076981) and (0.0074147, -0.0388809).
    arch_a, arch_b = _by_line(case, 5), _by_line(case, 6)
    assert arch_a.position == pytest.approx((-0.0159, 0.0077, 0.0), abs=1e-4)
    assert arch_b.position == pytest.approx((0.0074, -0.0389, 0.0), abs=1e-4)
    for arch in (arch_a, arch_b):
        assert abs(_axis(arch, (0, 1, 0))[2]) == pytest.approx(1.0, abs=1e-6)
    # Their openings (the file's -z) face each other, and the cylinder stands between them:
    # the midpoint of the two arches is (-0.0042461, -0.0155914).
    between = np.array([0.0074 - -0.0159, -0.0389 - 0.0077])
    assert _axis(arch_a, (0, 0, -1))[:2] @ between > 0.9 * np.linalg.norm(between)
    assert _axis(arch_b, (0, 0, -1))[:2] @ -between > 0.9 * np.linalg.norm(between)
    assert cylinder.position[:2] == pytest.approx((-0.0042, -0.0156), abs=0.002)


def test_case_09_converts_to_the_hand_computed_poses():
    case, _ = convert_case(CASES / "test-10-obj-09.txt", BLOCKS)
    assert case.lines == (1, 3, 5, 6, 7)
    assert len(case.notes) == 5
    # Line 6, an arch 1.obj at VPG (-0.4669134, -0.0260501, 0.0259891) turned upside down:
    # its opening (the file's -z) faces up; it sits on the belt at (0.0330866, -0.0260501).
    arch = _by_line(case, 6)
    assert arch.position == pytest.approx((0.0331, -0.0261, 0.0), abs=1e-4)
    assert _axis(arch, (0, 0, -1))[2] == pytest.approx(1.0, abs=1e-6)
    # Line 3, the cylinder 8.obj at VPG (-0.4700918, -0.0193417, 0.0505324): lying on its side
    # (radius 0.0224), its lowest point is 0.0505324 - 0.0224 - 0.001 = 0.0271324 m up, in
    # the upturned arch; its axis runs along rz = 1.98865 rad: (-0.4058, 0.9140).
    cylinder = _by_line(case, 3)
    assert cylinder.position == pytest.approx((0.0299, -0.0193, 0.0271), abs=1e-4)
    axis = _axis(cylinder, (0, 0, 1))
    assert axis[2] == pytest.approx(0.0, abs=1e-6)
    assert abs(axis[:2] @ np.array([-0.4058, 0.9140])) > math.cos(math.radians(1.0))
    # Line 1, the prism 0.obj at VPG (-0.4484588, -0.0739941), on a triangular face (the
    # file's y vertical): footprint centre (0.0515412, -0.0739941), to the 0.3 mm by which
    # the triangle's box (z from -0.0246 to 0.0240 in the file) is off the file's origin.
    prism = _by_line(case, 1)
    assert prism.position[:2] == pytest.approx((0.0515, -0.0740), abs=4e-4)
    assert abs(_axis(prism, (0, 1, 0))[2]) == pytest.approx(1.0, abs=1e-6)


def test_case_06_prism_stands_on_its_base_apex_up():
    case, _ = convert_case(CASES / "test-10-obj-06.txt", BLOCKS)
    # Line 1, 0.obj at VPG (-0.5980781, 0.0157707, 0.0252584): its centre is half the
    # triangle's height (0.0486 / 2 = 0.0243) plus 1 mm up, so it stands on its rectangle,
    # apex (the file's +z) up, at (-0.0980781, 0.0157707).
    prism = _by_line(case, 1)
    assert prism.position == pytest.approx((-0.0981, 0.0158, 0.0), abs=1e-4)
    assert _axis(prism, (0, 0, 1))[2] == pytest.approx(1.0, abs=1e-6)
    assert (prism.roll, prism.pitch) == (0.0, 0.0)


def test_vpg_frames_put_every_resting_object_on_the_table():
    # The evidence for V-REP's convention and SHAPE_FRAMES: every object on or beside VPG's
    # table (z > -0.1 m) has its lowest point REST_GAP_M (1 mm) above it, to 0.6 mm, but
    # one, which lies in an upturned arch.
    heights = {}
    for path in sorted(CASES.glob("*.txt")):
        for obj in parse_case(path):
            if obj.position[2] < -0.1:
                continue
            vertices = load_mesh(BLOCKS / obj.mesh).vertices
            rot = vpg_rotation(*obj.euler) @ SHAPE_FRAMES[obj.mesh]
            heights[(path.stem, obj.line)] = obj.position[2] + (vertices @ rot.T)[:, 2].min()
    assert len(heights) == 105
    off = {key: h for key, h in heights.items() if abs(h - REST_GAP_M) > 0.0006}
    assert list(off) == [("test-10-obj-09", 3)]
    assert off[("test-10-obj-09", 3)] > 0.02
    # V-REP's Euler order matters: Rz Ry Rx on the same angles leaves most objects in the air
    # or in the table.
    wrong = 0
    for path in sorted(CASES.glob("*.txt")):
        for obj in parse_case(path):
            if obj.position[2] < -0.1:
                continue
            rx, ry, rz = obj.euler
            rot = rotation_matrix(*np.degrees([rx, ry, rz])) @ SHAPE_FRAMES[obj.mesh]
            low = obj.position[2] + (load_mesh(BLOCKS / obj.mesh).vertices @ rot.T)[:, 2].min()
            wrong += abs(low - REST_GAP_M) > 0.0006
    assert wrong > 50


def test_importer_reproduces_the_shipped_scenarios(tmp_path):
    out = tmp_path / "vpg"
    cases = import_cases(sorted(CASES.glob("*.txt")), out)
    assert [c.name for c in cases] == [p.stem for p in sorted(CASES.glob("*.txt"))]
    assert sum(len(c.objects) for c in cases) == 52
    for case in cases:
        shipped = (VPG / f"{case.name}.toml").read_text()
        assert (out / f"{case.name}.toml").read_text() == shipped
        assert 3 <= len(load_scenario(out / f"{case.name}.toml").objects) <= 6
    # All 8 meshes go along (vpg-random draws from them), unchanged.
    assert sorted(p.name for p in (out / "blocks").iterdir()) == sorted(SHAPE_FRAMES)
    for name in SHAPE_FRAMES:
        assert (out / "blocks" / name).read_bytes() == (BLOCKS / name).read_bytes()
    assert not list(tmp_path.glob(".vpg-*"))


def test_scenario_text_round_trips_through_the_loader(tmp_path):
    case, _ = convert_case(CASES / "test-10-obj-05.txt", BLOCKS)
    shutil.copytree(BLOCKS, tmp_path / "blocks")
    path = tmp_path / "case.toml"
    path.write_text(scenario_text(case))
    loaded = load_scenario(path)
    assert len(loaded.objects) == len(case.objects)
    for got, want in zip(loaded.objects, case.objects, strict=True):
        assert got.shape == MESH and Path(got.mesh) == (tmp_path / want.mesh).resolve()
        assert got.position == want.position and got.color == want.color
        assert (got.roll, got.pitch, got.yaw) == (want.roll, want.pitch, want.yaw)


# ---------------------------------------------------------------------------- bad input


def _case(tmp_path: Path, text: str, name: str = "bad.txt") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


GOOD_LINE = "4.obj 0.5 0.5 0.5 -0.5 0.0 0.026 -1.5708 0.0 0.0\n"


@pytest.mark.parametrize(
    ("line", "pattern"),
    [
        ("4.obj 0.5 0.5 0.5 -0.5 0.0 0.026 -1.5708 0.0\n", r"line 3: expected 10 fields .* got 9"),
        (GOOD_LINE.strip() + " 7\n", r"line 3: expected 10 fields .* got 11"),
        ("4.obj 0.5 0.5 0.5 -0.5 zero 0.026 -1.5708 0.0 0.0\n", r"line 3: fields 2-10"),
        ("4.obj 2 0.5 0.5 -0.5 0.0 0.026 -1.5708 0.0 0.0\n", r"line 3: colour"),
        ("5.obj 0.5 0.5 0.5 -0.5 0.0 0.026 -1.5708 0.0 0.0\n", r"line 3 \(5.obj\): no known"),
    ],
)
def test_bad_case_line_names_file_and_line(tmp_path, line, pattern):
    path = _case(tmp_path, GOOD_LINE + "\n" + line)
    out = tmp_path / "out"
    with pytest.raises(VpgImportError) as info:
        import_cases([path], out, BLOCKS)
    assert isinstance(info.value, GsctlError)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    assert re.search(pattern, message), message
    assert not out.exists()


def test_a_bad_case_after_good_ones_writes_nothing(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    bad = _case(tmp_path, "4.obj 0.5 0.5\n")
    with pytest.raises(VpgImportError, match=r"bad.txt: line 1"):
        import_cases([CASES / "test-10-obj-00.txt", bad], out, BLOCKS)
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_importer_refuses_a_missing_or_broken_mesh(tmp_path):
    case = _case(tmp_path, GOOD_LINE, "case.txt")
    meshes = tmp_path / "blocks"
    meshes.mkdir()
    with pytest.raises(VpgImportError, match=r"case.txt: line 1 \(4.obj\): .*4.obj: cannot read"):
        import_cases([case], tmp_path / "out", meshes)
    (meshes / "4.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(VpgImportError, match=r"line 1 \(4.obj\): .*no face"):
        import_cases([case], tmp_path / "out", meshes)
    assert not (tmp_path / "out").exists()


MESH_SCENARIO = 'name = "m"\n[[objects]]\nshape = "mesh"\nmesh = "{mesh}"\nposition = [0, 0]\n'


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        (None, r"cannot read the mesh"),
        ("this is not a mesh\n", r"no vertex"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", r"no face"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", r"line 4: face index 9 names no vertex"),
        ("v 0 0 x\n", r"line 1: vertex coordinates are not numbers"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", r"encloses no volume"),
        (b"\x89PNG\r\n\x1a\n\xff\xfe", r"not an OBJ file \(not text\)"),
    ],
)
def test_bad_mesh_in_a_scenario_is_one_error_naming_file_and_object(tmp_path, content, pattern):
    mesh = tmp_path / "thing.obj"
    if isinstance(content, bytes):
        mesh.write_bytes(content)
    elif content is not None:
        mesh.write_text(content)
    path = tmp_path / "m.toml"
    path.write_text(MESH_SCENARIO.format(mesh="thing.obj"))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(f"{path}: object 1 (mesh thing.obj): "), message
    assert str(mesh) in message and re.search(pattern, message), message


@pytest.mark.parametrize(
    ("extra", "pattern"),
    [
        ('shape = "cube"\nmesh = "a.obj"\nposition = [0, 0]\n', r"'mesh' is only for"),
        ('shape = "mesh"\nposition = [0, 0]\n', r"missing required key 'mesh'"),
        ('shape = "mesh"\nmesh = 3\nposition = [0, 0]\n', r"'mesh' must be a file name"),
        ('shape = "cube"\nposition = [0, 0]\nroll = 400\n', r"'roll' must be a number"),
        ('shape = "cube"\nposition = [0, 0]\npitch = "x"\n', r"'pitch' must be a number"),
    ],
)
def test_bad_mesh_or_angle_keys_are_refused(tmp_path, extra, pattern):
    path = tmp_path / "k.toml"
    path.write_text('name = "k"\n[[objects]]\n' + extra)
    with pytest.raises(ScenarioError, match=pattern):
        load_scenario(path)


def test_cli_reports_a_bad_line_as_one_error(tmp_path):
    from gsctl.cli import app

    bad = _case(tmp_path, GOOD_LINE + "4.obj 1 2\n")
    out = tmp_path / "out"
    result = CliRunner().invoke(
        app, ["scenario", "import-vpg", str(bad), "--out", str(out), "--meshes", str(BLOCKS)]
    )
    assert result.exit_code == 1, result.output
    text = result.output.strip()
    assert text.startswith("error:") and "\n" not in text, text
    assert "bad.txt" in text and "line 2" in text
    assert not out.exists()


def test_cli_reports_a_missing_mesh_as_one_error(tmp_path):
    from gsctl.cli import app

    path = tmp_path / "m.toml"
    path.write_text(MESH_SCENARIO.format(mesh="gone.obj"))
    result = CliRunner().invoke(app, ["scenario", "check", str(path)])
    assert result.exit_code == 1, result.output
    text = result.output.strip()
    assert text.startswith("error:") and "m.toml: object 1 (mesh gone.obj)" in text, text


# ------------------------------------------------------------------- format and geometry


def test_mesh_geometry_of_the_vpg_blocks():
    cube = load_mesh(BLOCKS / "4.obj")
    assert cube.volume == pytest.approx(0.05**3, rel=0.02)
    assert np.allclose(cube.center_of_mass, 0.0, atol=1e-4)
    arch = load_mesh(BLOCKS / "1.obj")
    # 10 x 5 x 5 cm less a half-cylinder tunnel of radius 2.5 cm: 2.5e-4 - 4.9e-5 m^3.
    assert arch.volume == pytest.approx(2.5e-4 - math.pi * 0.025**2 / 2 * 0.05, rel=0.03)
    assert decomposition_path(BLOCKS / "1.obj") == BLOCKS / "1_vhacd.obj"
    assert decomposition_path(BLOCKS / "1.obj").is_file()
    assert not decomposition_path(BLOCKS / "4.obj").is_file()
    with pytest.raises(MeshError, match="cannot read"):
        load_mesh(BLOCKS / "5.obj")


def test_roll_and_pitch_turn_the_footprint_of_any_object():
    pillar = ObjectSpec("pillar", (0.0, 0.0, 0.0))
    assert object_size(pillar) == pytest.approx((0.05, 0.05, 0.10))
    lying = ObjectSpec("pillar", (0.0, 0.0, 0.0), pitch=90.0)
    assert object_size(lying) == pytest.approx((0.10, 0.05, 0.05))
    standing_cylinder = ObjectSpec("cylinder", (0.0, 0.0, 0.0), roll=90.0)
    assert object_size(standing_cylinder) == pytest.approx((0.045, 0.05, 0.045))
    corners = object_corners(ObjectSpec("pillar", (0, 0, 0), yaw=90.0, pitch=90.0), 0.1, 0.0)
    assert np.abs(corners - [0.1, 0.0]).max(axis=0) == pytest.approx((0.025, 0.05))


def test_tilted_and_mesh_objects_parse(tmp_path):
    shutil.copytree(BLOCKS, tmp_path / "blocks")
    path = tmp_path / "t.toml"
    path.write_text(
        'name = "t"\n[[objects]]\nshape = "plank"\nposition = [0.1, 0.1]\nroll = 90\n'
        '[[objects]]\nshape = "mesh"\nmesh = "blocks/6.obj"\nposition = [-0.1, 0, 0.01]\n'
        "pitch = -90\nyaw = 30\ncolor = [0.1, 0.2, 0.3]\n"
    )
    plank, pillar = load_scenario(path).objects
    assert (plank.roll, plank.pitch, plank.mesh) == (90.0, 0.0, "")
    assert pillar == ObjectSpec(
        MESH, (-0.1, 0.0, 0.01), 30.0, (0.1, 0.2, 0.3), 0.0, -90.0,
        str((tmp_path / "blocks" / "6.obj").resolve()),
    )  # fmt: skip
    assert pillar.label == "mesh 6.obj"


# ---------------------------------------------------------------------------- categories


def test_vpg_categories_are_registered():
    assert VPG_HARD in EVAL_DENSITIES and VPG_RANDOM in EVAL_DENSITIES
    files = scenario_set_files(VPG_HARD)
    assert [f.stem for f in files] == [f"test-10-obj-{i:02d}" for i in range(11)]
    assert [m.name for m in vpg_meshes()] == sorted(SHAPE_FRAMES)


def test_vpg_hard_runs_every_case_the_given_number_of_times():
    jobs, categories = plan_evaluation([VPG_HARD, VPG_RANDOM, COMPLICATED], [], 3, 1000)
    assert categories == [VPG_HARD, VPG_RANDOM, COMPLICATED]
    hard = [j for j in jobs if j.category == VPG_HARD]
    assert len(hard) == 33
    assert [Path(j.scenario).stem for j in hard[:12]] == [
        *(f"test-10-obj-{i:02d}" for i in range(11)),
        "test-10-obj-00",
    ]
    assert [j.episode for j in hard] == list(range(33))
    assert len({j.seed for j in hard}) == 33
    random_jobs = [j for j in jobs if j.category == VPG_RANDOM]
    assert [(j.scenario, j.episode) for j in random_jobs] == [("", 0), ("", 1), ("", 2)]
    # complicated keeps its rule: max(episodes, files) episodes, cycling.
    assert len([j for j in jobs if j.category == COMPLICATED]) == 11


def test_vpg_clutter_is_reproducible_and_inside_the_workspace():
    sim = SimConfig()
    a = vpg_clutter(np.random.default_rng(4), WS, sim)
    b = vpg_clutter(np.random.default_rng(4), WS, sim)
    assert a == b and len(a) == VPG_OBJECTS
    names = {Path(s.mesh).name for s in a}
    assert names <= set(SHAPE_FRAMES) and len(names) >= 6
    assert [s.color for s in a[:10]] == list(VPG_PALETTE)
    for spec in a:
        assert spec.shape == MESH and spec.position[2] >= sim.drop_height
        corners = object_corners(spec, *spec.position[:2])
        assert np.abs(corners).max() <= WS.half + 1e-9
    assert vpg_clutter(np.random.default_rng(5), WS, sim) != a


# ------------------------------------------------------------------- physics (PyBullet)


def _cell(sim=None):
    from gsctl.sim.cell import Cell

    config = preset("smoke")
    return Cell(sim or config.sim, config.workspace)


@pytest.mark.slow
def test_a_small_cube_rests_inside_the_arch_but_not_in_its_hull(tmp_path):
    from gsctl.sim.bullet import p

    cube = tmp_path / "cube.obj"
    cube.write_text(CUBE_OBJ)
    hull_only = tmp_path / "hull" / "1.obj"
    hull_only.parent.mkdir()
    shutil.copyfile(BLOCKS / "1.obj", hull_only)
    tops = {}
    for name, arch_mesh in (("decomposed", BLOCKS / "1.obj"), ("hull", hull_only)):
        with _cell() as cell:
            # The arch upside down: its opening (the file's -z) faces up, a 5 cm wide cradle.
            arch_spec = ObjectSpec(MESH, (0.0, 0.0, 0.0), roll=180.0, mesh=str(arch_mesh))
            cell.load([arch_spec])
            (small,) = cell.load([ObjectSpec(MESH, (0.0, 0.0, 0.07), mesh=str(cube))])
            cell.settle(480)
            centre, _ = p.getBasePositionAndOrientation(small, physicsClientId=cell.client)
            tops[name] = centre[2] + 0.005 - cell.belt_z
            # What a top-down camera sees over the arch's leg: its top.
            leg = cell.to_world(0.04, 0.0, 0.2)
            hit = p.rayTest(leg, leg - [0, 0, 0.3], physicsClientId=cell.client)[0]
            arch_top = hit[3][2] - cell.belt_z
    assert arch_top == pytest.approx(0.05, abs=0.001)
    # Decomposed, the cube drops into the opening (2.5 cm deep): its top stays 1 cm below the
    # arch's. V-HACD's parts cut the curved opening by chords, about 2 mm deep.
    assert tops["decomposed"] < arch_top - 0.01
    # As a convex hull, the opening is filled and the cube rests on top of it.
    assert tops["hull"] > arch_top + 0.008


@pytest.mark.slow
def test_mesh_objects_weigh_grip_and_show_like_the_built_in_shapes():
    from gsctl.sim.bullet import p
    from gsctl.sim.shapes import LATERAL_FRICTION

    red = (0.9, 0.1, 0.1)
    with _cell() as cell:
        spec = ObjectSpec(MESH, (0.05, -0.03, 0.0), color=red, mesh=str(BLOCKS / "6.obj"))
        (body,) = cell.load([spec])
        info = p.getDynamicsInfo(body, -1, physicsClientId=cell.client)
        assert info[0] == pytest.approx(DENSITY_KG_M3 * load_mesh(BLOCKS / "6.obj").volume)
        assert info[1] == pytest.approx(LATERAL_FRICTION)
        # Standing 10 cm tall on the belt, its true surface on the belt (no collision margin).
        position, _ = p.getBasePositionAndOrientation(body, physicsClientId=cell.client)
        assert position[2] - cell.belt_z == pytest.approx(0.05, abs=0.001)
        color, height = cell.observe()
        ws = cell.ws
        col = int((0.05 + ws.half) / ws.pixel_size)
        row = int((-0.03 + ws.half) / ws.pixel_size)
        assert height[row, col] == pytest.approx(0.10, abs=0.004)
        assert np.abs(color[row, col] / 255.0 - red).max() < 0.25


@pytest.mark.slow
@pytest.mark.parametrize(("mesh", "pitch"), [("4.obj", 0.0), ("6.obj", 90.0), ("8.obj", 0.0)])
def test_a_mesh_object_can_be_grasped_and_placed(mesh, pitch):
    # The jaws hold by friction; a mesh body with no collision margin slips out of them.
    from gsctl.sim.cell import Cell
    from gsctl.sim.primitives import grasp

    config = preset("lite")
    with Cell(config.sim, config.workspace) as cell:
        cell.load([ObjectSpec(MESH, (0.0, 0.0, 0.0), pitch=pitch, mesh=str(BLOCKS / mesh))])
        top = cell.surface_height(0.0, 0.0, 0.006)
        outcome = grasp(cell, cell.to_world(0.0, 0.0, top), 0.0)
        assert outcome.grasped and outcome.placed, outcome.reason


@pytest.mark.slow
def test_a_tilted_built_in_shape_starts_on_its_side():
    from gsctl.sim.bullet import p

    with _cell() as cell:
        (body,) = cell.load([ObjectSpec("pillar", (0.0, 0.0, 0.0), yaw=30.0, pitch=90.0)])
        low, high = p.getAABB(body, physicsClientId=cell.client)
        assert high[2] - cell.belt_z == pytest.approx(0.05, abs=0.003)
        assert cell.at_rest()


@pytest.mark.slow
def test_shipped_vpg_cases_pass_the_scenario_check():
    from gsctl.sim.scenario_check import check_scenario

    config = preset("lite")
    for path in scenario_set_files(VPG_HARD):
        scene = check_scenario(path, config.workspace, config.sim)
        assert 3 <= len(scene.objects) <= 6


@pytest.mark.slow
def test_importer_decomposes_only_the_concave_arch(tmp_path):
    from gsctl.sim.shapes import write_decomposition

    out = tmp_path / "vpg"
    import_cases([CASES / "test-10-obj-00.txt"], out, decompose=write_decomposition)
    made = sorted(p.name for p in (out / "blocks").glob("*_vhacd.obj"))
    assert made == ["1_vhacd.obj"]
    text = (out / "blocks" / "1_vhacd.obj").read_text()
    assert sum(line.startswith("o ") for line in text.splitlines()) > 1


@pytest.mark.slow
def test_vpg_random_reset_drops_thirty_blocks():
    from gsctl.sim.env import GraspSlideEnv

    env = GraspSlideEnv(preset("smoke"))
    try:
        _, info = env.reset(seed=3, options={"density": VPG_RANDOM})
        assert info["objects"] == VPG_OBJECTS
        assert info["objects_left"] >= VPG_OBJECTS - 6
        _, info = env.reset(seed=3, options={"density": VPG_HARD})
        assert 3 <= info["objects"] == info["objects_left"] <= 6
    finally:
        env.close()


@pytest.mark.slow
def test_test_vpg_writes_the_evaluation_contract(tmp_path):
    from gsctl.cli import app
    from gsctl.core.schemas import EVAL_EPISODE_COLUMNS as EPISODE_COLUMNS
    from gsctl.core.schemas import SUMMARY_COLUMNS

    out = tmp_path / "run"
    result = CliRunner().invoke(
        app,
        ["test-vpg", "--policy", "random", "--preset", "smoke", "--episodes", "1",
         "--workers", "1", "--out", str(out), "--quiet"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    for needle in ("vpg-random", "vpg-hard", "VPG, Table I", "82.7", "SPOT", "95.0"):
        assert needle in result.output, result.output
    with (out / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(EPISODE_COLUMNS)
    assert [r["category"] for r in rows] == [VPG_RANDOM] + [VPG_HARD] * 11
    with (out / "summary.csv").open() as f:
        summary = list(csv.DictReader(f))
    assert list(summary[0]) == list(SUMMARY_COLUMNS)
    assert [r["category"] for r in summary] == [VPG_RANDOM, VPG_HARD]
    assert (out / "run.json").is_file()


def test_the_importer_needs_neither_torch_nor_pybullet():
    import subprocess
    import sys

    code = "import gsctl.scenes.vpg, sys; print('pybullet' in sys.modules, 'torch' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert result.stdout.strip() == "False False"
