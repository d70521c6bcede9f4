"""Configuration: frozen dataclasses, the names they take, and the method's constants.

Every constant of the method lives here and is passed in to the code that uses
it; nothing downstream re-types a workspace bound, a pixel size or a reward.
A run writes its `Config` to `config.json` (`to_dict`) and reads it back with
`Config.from_dict`. The presets are gsctl.core.presets', the `--set section.field=value`
overrides gsctl.core.settings'.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

from gsctl.core.errors import GsctlError

ACTION_NAMES: tuple[str, ...] = ("grasp", "left_slide", "right_slide")
"""The three primitives, in the order of the Q-network's first output axis."""

DENSITIES: dict[str, tuple[int, int]] = {"min": (6, 10), "medium": (15, 20), "max": (25, 30)}
"""Random clutter densities: inclusive object-count ranges."""

PACKED = "packed"
"""Scene kind of a random packed grid that the jaws cannot enter
(gsctl.scenes.scenarios.packed_layout)."""

COMPLICATED = "complicated"
"""Evaluation category of the hand-designed locking scenarios (scenarios/complicated/)."""

VPG_HARD = "vpg-hard"
"""Evaluation category of VPG's 11 hand-designed test cases (scenarios/vpg/, docs/vpg.md)."""

VPG_RANDOM = "vpg-random"
"""Evaluation category of VPG's random clutter: VPG_OBJECTS of its block meshes."""

VPG_OBJECTS = 30
"""Objects of a `vpg-random` clutter (VPG's Table I)."""


@dataclass(frozen=True)
class ScenarioSet:
    """An evaluation category whose scenes are the scenario files of one folder."""

    folder: str
    """The folder under the repository's scenarios/."""
    per_file: bool
    """True: `--episodes N` runs every file N times; False: N episodes that cycle through
    the files, every file at least once."""


SCENARIO_SETS: dict[str, ScenarioSet] = {
    COMPLICATED: ScenarioSet("complicated", per_file=False),
    VPG_HARD: ScenarioSet("vpg", per_file=True),
}
"""The categories made of scenario files, by name."""

EVAL_DENSITIES: tuple[str, ...] = (*DENSITIES, COMPLICATED, PACKED, VPG_HARD, VPG_RANDOM)
"""What `gsctl eval --density` accepts."""

VPG_CATEGORIES: tuple[str, ...] = (VPG_RANDOM, VPG_HARD)
"""The categories of VPG's Tables I and II, in that order (`gsctl test-vpg`)."""

SETTLED_SCENES: tuple[str, ...] = (VPG_RANDOM,)
"""Categories whose scene is what lies in the workspace once its drop has settled, as in
VPG's protocol: an object the drop throws out before the first action is not one of the
episode's `objects`. Elsewhere every object of the scene counts."""

BLOCKS = "blocks"
"""Object set of the paper's 10 shapes: the objects of every scene unless another is chosen."""

OBJECT_SETS: tuple[str, ...] = (BLOCKS, "random", "daily", "mixed")
"""What random clutter can be made of (`sim.object_set`; gsctl.scenes.object_sets, docs/novel.md):
the 10 shapes, pybullet_data's procedural test objects, its household objects, or half
blocks and half procedural training objects."""

NOVEL_SETS: tuple[str, ...] = ("random", "daily")
"""The object sets of objects no policy trains on (`gsctl test-novel`'s default)."""


def clutter_category(object_set: str, density: str) -> str:
    """The evaluation category of random clutter of `density` made of `object_set`: the
    density itself for blocks (`min`), else `<set>-<density>` (`random-min`)."""
    return density if object_set == BLOCKS else f"{object_set}-{density}"


def clutter_of(category: str) -> tuple[str, str] | None:
    """(object set, density) of a random-clutter category (`clutter_category`), or None."""
    if category in DENSITIES:
        return BLOCKS, category
    object_set, _, density = category.rpartition("-")
    if object_set in OBJECT_SETS and object_set != BLOCKS and density in DENSITIES:
        return object_set, density
    return None


CATEGORIES: tuple[str, ...] = (*DENSITIES, COMPLICATED)
"""The categories of the paper's Table 1, in its order (`gsctl test-clutter`)."""

PAPER_TABLE1: dict[str, tuple[float, float]] = {
    "min": (0.84, 0.96),
    "medium": (0.82, 0.95),
    "max": (0.74, 0.82),
    "complicated": (0.65, 0.73),
}
"""The paper's Table 1 (V-REP, DenseNet-121): success rate and grasp success per category."""

Z95 = 1.96
"""Normal quantile of a two-sided 95% confidence interval."""

PRESETS: tuple[str, ...] = ("paper", "lite", "smoke")
"""Configuration presets (`preset`)."""

METHODS: tuple[str, ...] = ("gs", "baseline")
"""Learners: G&S deep Q-learning and the paper's supervised baseline."""
REPLAY_TARGETS: tuple[str, ...] = ("recompute", "stored")
"""What a replayed transition is trained toward (`train.replay_targets`)."""
NULL_TARGETS: tuple[str, ...] = ("bootstrap", "reward")
"""What an action that changed nothing is trained toward (`train.null_target`)."""

POLICIES: tuple[str, ...] = ("learned", "heuristic", "random")
"""Policies an evaluation can run."""

FEEDS: tuple[str, ...] = ("drop", "belt")
"""How a clutter enters the cell (`sim.feed`): dropped over the workspace, or carried in on
the moving belt until the IR beam at the workspace's edge is broken (the paper's way)."""

EXPORT_FORMATS: tuple[str, ...] = ("torchscript", "onnx")
"""Formats `gsctl export` writes."""

BACKBONES: tuple[str, ...] = ("densenet121", "resnet101", "dense_lite", "res_lite")
"""Trunk architectures `model.backbone` can name."""

FINGER_TRAVEL_M = 0.055
"""Travel of each RG2-like finger from closed to open, metres (opening 0 to 2 x travel)."""
FINGER_THICKNESS_M = 0.012
"""Extent of a finger along the jaw axis, metres."""
FINGER_WIDTH_M = 0.022
"""Extent of a finger pad across the jaw axis, metres."""
GRIPPER_MAX_OPENING_M = 2.0 * FINGER_TRAVEL_M
"""Full opening between the pads, metres (the RG2's 110 mm)."""


class ConfigError(GsctlError):
    """A configuration value or file that cannot be used; the message names it."""


@dataclass(frozen=True)
class WorkspaceConfig:
    """The square workspace on the belt and its heightmap grid."""

    size_m: float = 0.448
    """Side of the square workspace, metres."""
    pixels: int = 224
    """Heightmap side, pixels (the heightmap is pixels x pixels)."""
    origin_world: tuple[float, float, float] = (0.45, 0.0, 0.3)
    """Workspace-frame origin (centre of the workspace on the belt surface) in world metres."""

    @property
    def pixel_size(self) -> float:
        """Side of one heightmap pixel, metres."""
        return self.size_m / self.pixels

    @property
    def half(self) -> float:
        """Half the workspace side, metres."""
        return self.size_m / 2.0


@dataclass(frozen=True)
class SimConfig:
    """The PyBullet work cell: physics, robot motion, sensors, primitives."""

    time_step: float = 1.0 / 240.0
    """Physics step, seconds."""
    solver_iterations: int = 50
    """PyBullet constraint-solver iterations per step."""
    feed: str = "drop"
    """How a clutter enters: 'drop' spawns it over the workspace, 'belt' upstream on the belt."""
    object_set: str = BLOCKS
    """What random clutter is made of where no evaluation category names it (training's
    clutter, resets without a scene): blocks, random, daily or mixed (docs/novel.md)."""
    belt_speed: float = 0.15
    """Conveyor surface speed while feeding, m/s."""
    drop_height: float = 0.12
    """Height above the belt from which random clutter objects are dropped, metres."""
    settle_steps: int = 240
    """Maximum physics steps to let a dropped or pushed scene come to rest."""
    joint_speed_scale: float = 0.5
    """Fraction of the UR5's rated joint speeds used for motions."""
    teleport_free_space: bool = True
    """Skip physics for arm moves along planner-verified free paths (contacts stay simulated)."""
    grasp_depth: float = 0.02
    """How far below the surface height at p the fingertips go for a grasp, metres."""
    min_grasp_height: float = 0.008
    """Lowest fingertip height above the belt for a grasp, metres (never into the belt)."""
    slide_length: float = 0.08
    """Length of a slide (straight push), metres."""
    slide_height: float = 0.012
    """Minimum fingertip height above the belt during a slide, metres."""
    approach_height: float = 0.15
    """Height above the target of the pre-grasp / pre-slide pose, metres."""
    gripper_force: float = 20.0
    """Finger closing force, newtons."""
    gripper_speed: float = 0.11
    """Rate of change of the gripper opening while it opens or closes, m/s (RG2: up to 0.127)."""
    finger_friction: float = 0.9
    """Lateral friction coefficient of the finger pads (friction anchors on)."""
    linear_speed: float = 0.1
    """Tool-point speed of straight-line moves (descend, lift, slide), m/s."""
    max_push_force: float = 60.0
    """A slide stops early when the contact force exceeds this, newtons."""
    planning_checks: int = 4000
    """Budget of one OMPL RRT-Connect search, collision checks: a search that has not joined
    start and goal after this many gives up. A count, not a time, so that a query ends the
    same way on a busy machine as on an idle one (4000 take about 1 s on a 2-core Xeon)."""
    planning_time: float = 10.0
    """Wall-clock cap of one search, seconds: a safety net for machines far slower than that;
    `planning_checks` ends a search first."""
    planner: str = "ompl"
    """Motion planner: 'ompl' (RRT-Connect) or 'straight' (joint-space line, for tests)."""
    change_area_m2: float = 3.0e-4
    """A slide changed the scene when at least this much area changed height, square metres."""
    change_height_m: float = 0.01
    """Height difference that counts a heightmap pixel as changed, metres."""
    no_change_limit: int = 10
    """Episode ends after this many consecutive actions that changed nothing."""
    max_actions: int = 0
    """Action cap per episode; 0 means max(30, 3 N)."""
    perspective_camera: bool = True
    """Fuse the perspective sensor's point cloud with the orthographic sensor's heightmap."""
    camera_ray_top: float = 0.5
    """Height above the belt where the orthographic sensor's vertical rays start, metres."""
    perspective_eye: tuple[float, float, float] = (0.55, 0.0, 0.55)
    """Perspective camera position in the workspace frame (beyond +x, facing the robot), metres."""
    perspective_target: tuple[float, float, float] = (0.045, 0.0, 0.0)
    """Workspace-frame point the perspective camera looks at (centres the workspace), metres."""
    perspective_fov_deg: float = 32.0
    """Vertical field of view of the perspective camera, degrees (the workspace just fits)."""
    perspective_resolution: tuple[int, int] = (256, 192)
    """Perspective sensor image (width, height), pixels."""
    overview_eye: tuple[float, float, float] = (0.75, -0.85, 0.75)
    """Eye of the overview camera of videos (robot, belt and basket in view), workspace frame, m."""
    overview_target: tuple[float, float, float] = (-0.2, -0.05, 0.0)
    """Workspace-frame point the overview camera looks at, metres."""
    overview_fov_deg: float = 55.0
    """Vertical field of view of the overview camera, degrees."""
    video_frame_steps: int = 24
    """Physics steps between video frames while recording (0.1 s of simulated time)."""
    camera_near: float = 0.05
    """Near clipping plane of the cameras, metres."""
    camera_far: float = 2.0
    """Far clipping plane of the perspective camera, metres."""
    perspective_fuse_margin: float = 0.002
    """A perspective point overrides a pixel's ray height and colour only when higher by this, m."""
    drop_spacing: float = 0.01
    """Vertical gap between a dropped clutter object and those stacked below it, metres."""
    clutter_region: float = 0.7
    """Random clutter positions lie within this fraction of the workspace half-side."""
    scenario_penetration_tol: float = 0.001
    """Largest initial interpenetration of two scenario objects a check accepts, metres."""
    gui: bool = False
    """Open PyBullet's GUI window (needs a display)."""
    belt_margin: float = 0.06
    """Belt width beyond each x side of the workspace, metres."""
    rail_height: float = 0.02
    """Height above the belt of the guard rail along the belt's edge on the robot's side,
    metres; 0 for none. The rail's inner face is at the workspace's edge, so clutter cannot
    spill into the circle the UR5's shoulder sweeps as the base turns (about 0.19 m)."""
    rail_width: float = 0.01
    """Thickness of that rail along x, metres."""
    belt_upstream: float = 0.9
    """Belt length upstream (+y) of the workspace's upstream edge, metres."""
    belt_runout: float = 0.06
    """Belt length downstream (-y) of the IR beam, metres."""
    belt_friction: float = 0.8
    """Lateral friction coefficient of the belt surface."""
    feed_distance: float = 0.45
    """How far upstream (+y) of their scene positions belt-fed objects start, metres."""
    beam_height: float = 0.008
    """Height of the belt's IR beam above the belt surface, metres."""
    basket_center: tuple[float, float] = (0.0, -0.45)
    """World (x, y) of the basket's centre, metres."""
    basket_size: float = 0.26
    """Inner side of the square basket, metres."""
    basket_floor_z: float = 0.15
    """World height of the basket's inner floor, metres."""
    basket_wall_height: float = 0.12
    """Height of the basket's walls above its floor, metres."""
    release_height: float = 0.14
    """Tool height above the basket rim where a held object is released, metres."""
    collision_margin: float = 0.004
    """Clearance the planner keeps between the arm and the obstacles, metres."""
    plan_resolution: float = 0.02
    """Largest joint step between collision-checked waypoints of a planned path, radians."""
    settle_speed: float = 0.01
    """Objects count as at rest below this linear speed, m/s."""
    descend_force_limit: float = 30.0
    """A descent onto the target stops (collision) when the finger contact force exceeds this, N."""
    surface_window: float = 0.006
    """Radius of the heightmap window whose maximum is the surface height at p, metres."""
    contact_clearance: float = 0.01
    """A descent is simulated from this far above its lowest collision-free pose, metres."""
    retreat_height: float = 0.03
    """Simulated lift after a slide before the free-space move home, metres."""

    def action_cap(self, objects: int) -> int:
        """The episode's action cap for a clutter of `objects`."""
        return self.max_actions if self.max_actions > 0 else max(30, 3 * objects)


@dataclass(frozen=True)
class RewardConfig:
    """The reward scheme of the paper's section 3."""

    placed: float = 1.0
    """Object grasped and placed in the basket."""
    grasped: float = 0.8
    """Object grasped (jaw beam broken) but dropped before the basket."""
    slide_changed: float = 0.5
    """A slide that changed the scene; 0 with --no-slide-rewards."""
    failed: float = 0.0
    """Anything else."""
    lost_fails: bool = True
    """An action after which an object has left the workspace earns `failed`: a fault, as
    the sensors can no longer see the object, whatever else the action did."""


@dataclass(frozen=True)
class ModelConfig:
    """The Q-network: three FCNs (grasp, left_slide, right_slide) x R rotations."""

    backbone: str = "densenet121"
    """Trunk architecture: densenet121, resnet101, dense_lite, res_lite."""
    rotations: int = 16
    """Number of heightmap rotations R; rotation i has yaw i * 360 / R degrees."""
    depth: bool = True
    """Use the depth (DDD) trunk beside the RGB trunk; False is the no-depth ablation."""
    memory_efficient: bool = True
    """Recompute DenseNet concatenation/BN/ReLU/1x1 conv in backward (Pleiss et al. 2017)."""
    width: int = 32
    """Growth rate / base width of the lite trunks (ignored by densenet121 and resnet101)."""
    head_channels: int = 64
    """Channels of the first 1x1 convolution of each FCN head."""
    color_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    """ImageNet RGB mean used to normalise colour in 0..1."""
    color_std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    """ImageNet RGB standard deviation."""
    height_mean: float = 0.01
    """Mean subtracted from heights, metres."""
    height_std: float = 0.03
    """Standard deviation heights are divided by, metres."""
    bf16: bool = False
    """bf16 autocast for decisions; off: on lite it moved Q by 0.5, the argmax on 6 of 20 maps."""
    channels_last: bool = True
    """Run the FCNs in channels-last memory format (measured faster on CPU convolutions)."""
    fold_bn: bool = True
    """In eval mode, fold each batch norm that follows a convolution into its weights."""


@dataclass(frozen=True)
class TrainConfig:
    """The learner and the training loop."""

    method: str = "gs"
    """'gs' (deep Q-learning, the paper's method) or 'baseline' (binary classification)."""
    episodes: int = 3000
    """Training episodes (clutters cleared or cut off)."""
    objects: int = 10
    """Objects per training clutter (the paper's N)."""
    objects_max: int = 0
    """When above `objects`, each episode draws its object count uniformly from
    objects..objects_max (from the episode's seed); 0 keeps every clutter at `objects`."""
    packed_fraction: float = 0.0
    """Share of training episodes, drawn from each episode's seed, that start from a packed
    grid (see gsctl.scenes.scenarios.packed_layout) instead of random clutter; 0 trains on
    clutter."""
    gamma: float = 0.5
    """Discount factor (the paper does not state it; VPG uses 0.5)."""
    null_target: str = "bootstrap"
    """Target of a null action, one that grasped nothing and failed the change test
    (`sim.change_area_m2`, `sim.change_height_m`) between s and s': 'bootstrap' trains it
    toward r + gamma * max Q(s') like any other (the paper's Eq. 2 read literally), 'reward'
    toward r alone, as VPG sets the future to 0 when it detects no change."""
    lr: float = 1e-2
    """SGD learning rate."""
    momentum: float = 0.9
    """SGD momentum."""
    weight_decay: float = 1e-3
    """SGD weight decay."""
    huber_delta: float = 1.0
    """Huber loss threshold."""
    epsilon_start: float = 0.3
    """Exploration probability at the first episode."""
    epsilon_end: float = 0.1
    """Exploration probability reached at `epsilon_decay_episodes`."""
    epsilon_decay_episodes: int = 3000
    """Episodes over which epsilon decays linearly."""
    replay_capacity: int = 10000
    """Transitions kept in the prioritized replay memory."""
    replay_batch: int = 2
    """Replayed transitions trained on after each new one (k)."""
    replay_alpha: float = 0.6
    """Prioritization exponent alpha."""
    replay_beta_start: float = 0.4
    """Importance-sampling exponent at the start; annealed to 1 over training."""
    replay_eps: float = 1e-3
    """Added to |TD error| so no transition has zero priority."""
    double_q: bool = False
    """Use a target network for the bootstrap term (double DQN)."""
    target_sync: int = 200
    """Iterations between target-network syncs when double_q is on."""
    replay_targets: str = "recompute"
    """What a replayed transition is trained toward: 'recompute' evaluates r + gamma max
    Q(s') with the current weights at every replay (0.2.0: a full pass over s' per replayed
    transition); 'stored' trains toward the label the memory keeps for it, computed when it
    was last trained on as the new transition or relabelled (VPG keeps the first label)."""
    label_refresh: int = 4
    """With replay_targets 'stored': every this many updates the replayed transition of the
    batch whose label is oldest is labelled anew with the current weights (one pass over
    its s'); 0 never relabels, as VPG."""
    reuse_target_maps: bool = True
    """Act on the Q maps made for the last update's target (one step old, as VPG): a pass fewer."""
    actor_bootstrap: bool = True
    """With actors: a new transition's max Q(s') is the one its actor computed to decide on
    s' (weights an episode or two old) rather than a learner pass over s'; a pass fewer.
    False bootstraps on the learner's weights."""
    slide_rewards: bool = True
    """Slides that change the scene earn RewardConfig.slide_changed; False is the ablation."""
    slide_gain: bool = False
    """A slide that changes the scene earns what it raised the network's own best grasp
    value, clip(max grasp Q(s') - max grasp Q(s), 0, RewardConfig.slide_changed), recomputed
    at every update, instead of slide_changed (the gs-gain variant; a departure, off)."""
    demo_episodes: int = 0
    """Heuristic-policy episodes whose transitions fill the replay memory before the first
    training episode (the gs-demo variant; a departure); 0: none."""
    demo_updates: int = 1000
    """Replay-only updates on those demonstrations before the first training episode
    (only with demo_episodes above 0)."""
    pretrained: str = ""
    """Local state-dict file for the trunks (ImageNet, or `gsctl pretrain`); empty: from
    scratch."""
    init: str = ""
    """Checkpoint whose weights and episode counter warm-start a new run; empty: none."""
    checkpoint_every: int = 50
    """Episodes between numbered checkpoints (latest.pt is written every episode)."""
    seed: int = 0
    """Seed of the whole run (scenes, exploration, network initialisation)."""
    device: str = "auto"
    """'auto', 'cpu' or 'cuda'."""
    actors: int = 0
    """Actor processes that play episodes in parallel on Ray while this process learns
    (gsctl.train.actors); 0 is the sequential loop, bit-for-bit reproducible from the seed."""
    updates_per_step: int = 1
    """Learner updates per collected transition: the first trains on the new transition
    plus k replayed ones (the paper's step), each further one on k + 1 replayed ones."""
    publish_every: int = 1
    """Learner updates between two publications of the weights to the actors; an actor
    loads the latest before each decision, so its next actions know what its last ones
    taught the learner, as in the sequential loop."""


@dataclass(frozen=True)
class EvalConfig:
    """The evaluation protocol."""

    episodes: int = 30
    """Episodes per density (per file for scenarios)."""
    seed: int = 1000
    """Seed of the evaluation; episode i of a category always gets the same scene."""
    learn: bool = False
    """Test-time learning (VPG learns at test time)."""
    learn_lr: float = 1e-4
    """Learning rate for test-time learning."""
    rules: str = "guard"
    """Evaluation rules of the greedy policies, a spec of gsctl.agents.rules
    (docs/rules.md): "paper" is the paper's plain Eq. 3, "gsctl" every rule at its
    validated value."""


LEGACY_RULE_FIELDS: tuple[str, ...] = (
    "guard",
    "guard_radius_m",
    "slide_margin",
    "slide_after_failed_grasps",
    "grasp_clearance",
    "avoid_failed_grasps",
)
"""`eval` fields of gsctl 0.1 configs that `eval.rules` replaces (read and converted)."""


def legacy_rules(section: dict[str, Any]) -> str:
    """The `eval.rules` spec equivalent to a gsctl 0.1 `eval` section's separate fields
    (missing fields take their 0.1 defaults: guard on, radius 0.02 m, nothing else)."""
    radius = section.get("guard_radius_m", 0.02)
    items = []
    if section.get("guard", True):
        items.append(f"guard={radius:g}")
    if section.get("grasp_clearance", False):
        items.append("grasp-clearance")
    if section.get("avoid_failed_grasps", False):
        items.append(f"avoid-failed-grasps={radius:g}")
    if section.get("slide_after_failed_grasps", 0):
        items.append(f"slide-after-failed-grasps={int(section['slide_after_failed_grasps'])}")
    if section.get("slide_margin", 0.0):
        items.append(f"slide-margin={float(section['slide_margin']):g}")
    return ",".join(items) or "paper"


@dataclass(frozen=True)
class Config:
    """One run: the preset name and all its parts."""

    preset: str = "paper"
    """Preset this config was built from."""
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    """Workspace and heightmap grid."""
    sim: SimConfig = field(default_factory=SimConfig)
    """Work cell."""
    rewards: RewardConfig = field(default_factory=RewardConfig)
    """Reward scheme."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """Q-network."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Learner and loop."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Evaluation protocol."""

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form, the content of config.json."""
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        """config.json text."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @staticmethod
    def from_dict(data: dict[str, Any], source: str = "config") -> Config:
        """Rebuild a Config from `to_dict` output; unknown or mistyped fields raise ConfigError.

        A config saved before `sim.planning_checks` existed used `sim.planning_time` as the
        search's time limit; it now is a safety cap only, so such a config gets the current
        default cap (and the default check budget), not its old limit. A config of gsctl
        0.1 with separate evaluation-rule fields gets the equivalent `eval.rules`. A config
        saved before `train.replay_targets` existed gets "recompute", what it ran with,
        whatever the default.
        """
        sim = data.get("sim") if isinstance(data, dict) else None
        if isinstance(sim, dict) and "planning_checks" not in sim:
            sim = {**sim, "planning_time": SimConfig().planning_time}
            data = {**data, "sim": sim}
        train = data.get("train") if isinstance(data, dict) else None
        if isinstance(train, dict) and "replay_targets" not in train:
            # Written before the field: that learner recomputed every replayed target.
            data = {**data, "train": {**train, "replay_targets": "recompute"}}
        section = data.get("eval") if isinstance(data, dict) else None
        if isinstance(section, dict) and any(k in section for k in LEGACY_RULE_FIELDS):
            kept = {k: v for k, v in section.items() if k not in LEGACY_RULE_FIELDS}
            data = {**data, "eval": {**kept, "rules": legacy_rules(section)}}
        return _build(Config, data, source)

    def with_overrides(self, **sections: dict[str, Any]) -> Config:
        """A copy with fields of the named sections replaced, e.g. train={"seed": 3}."""
        updates = {}
        for name, values in sections.items():
            part = getattr(self, name)
            known = {f.name for f in fields(part)}
            for key in values:
                if key not in known:
                    raise ConfigError(f"{name}.{key}: no such configuration field")
            updates[name] = replace(part, **values)
        return replace(self, **updates)


def _build(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table of fields, got {type(data).__name__}")
    kwargs = {}
    by_name = {f.name: f for f in fields(cls)}
    for key, value in data.items():
        if key not in by_name:
            raise ConfigError(f"{where}.{key}: no such configuration field")
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            kwargs[key] = _build(type(default), value, f"{where}.{key}")
        elif isinstance(default, tuple):
            kwargs[key] = tuple(value)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where}.{key}: expected true or false, got {value!r}")
            kwargs[key] = value
        elif isinstance(default, float):
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ConfigError(f"{where}.{key}: expected a number, got {value!r}")
            kwargs[key] = float(value)
        elif isinstance(default, int):
            if not isinstance(value, int) or isinstance(value, bool):
                raise ConfigError(f"{where}.{key}: expected an integer, got {value!r}")
            kwargs[key] = value
        else:
            kwargs[key] = value
    return cls(**kwargs)


def rotation_yaw_deg(index: int, rotations: int) -> float:
    """World yaw of rotation `index` of `rotations`: index * 360 / rotations degrees."""
    return index * 360.0 / rotations


def rotation_yaw_rad(index: int, rotations: int) -> float:
    """World yaw of rotation `index`, radians."""
    return math.radians(rotation_yaw_deg(index, rotations))
