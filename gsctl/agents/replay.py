"""Stochastic prioritized experience replay (Schaul et al. 2016, proportional variant).

Transition `i` has priority `p_i = |delta_i| + eps` (delta: its latest TD error, or
|label - p| for the classification baseline) and is drawn with probability
`P(i) = p_i^alpha / sum_j p_j^alpha`; alpha = 0 is uniform replay. A draw is
corrected by the importance-sampling weight `w_i = (N P(i))^-beta`, divided by the
largest weight any stored transition could get (that of the lowest priority), so
every weight lies in (0, 1] and does not depend on which others share the batch:
with the small batches of this method (1-2 replayed transitions), normalising by
the batch maximum would set every lone draw's weight to 1 and undo the correction.
beta is annealed from `TrainConfig.replay_beta_start` to 1 over training
(`beta_at`).

`sample` draws without replacement (no transition twice in one batch), one
draw at a time from the renormalised remaining probabilities, so a single draw
follows P(i) exactly and a batch is close to it while k << N. P(i) is computed
over the whole memory on every call: O(N) numpy work, microseconds at the
capacities used here, so no sum tree is needed.

Memory: heights are kept as float16 (0.03 mm resolution at 5 cm, far below a
pixel's height noise) and handed back as float32. When a transition's state
equals the previous transition's next state (consecutive steps of an episode),
the stored arrays are shared, so a run keeps about one copy of each state, in
memory and on disk alike (gsctl.train.replay_files stores each distinct state once per file).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from gsctl.core.actions import Action

HEIGHT_STORAGE_DTYPE = np.float16
"""Dtype of the stored heightmaps (halves their memory; restored to float32 on read)."""


@dataclass(frozen=True, eq=False)
class Transition:
    """One step of experience: (s, a, r, s', done) plus the outcome's success.

    Arrays are heightmaps of one step: `color` (H, W, 3) uint8 and `height`
    (H, W) float32 metres above the belt, for the state the action was chosen in
    and for the state after it. Equality is identity (arrays have no single truth value).
    """

    color: np.ndarray
    """(H, W, 3) uint8 colour heightmap of the state s."""
    height: np.ndarray
    """(H, W) float32 height heightmap of s, metres."""
    action: Action
    """The executed action a."""
    reward: float
    """The reward r earned by a."""
    next_color: np.ndarray
    """(H, W, 3) uint8 colour heightmap of the next state s'."""
    next_height: np.ndarray
    """(H, W) float32 height heightmap of s', metres."""
    done: bool
    """s' is terminal (workspace empty): no future reward. A truncated episode is not done."""
    success: bool | None = None
    """The primitive did what it is for (grasp placed the object, slide changed the scene);
    None derives it from the reward with the learner's RewardConfig."""


def _restored(stored: Transition) -> Transition:
    """A transition as the memory keeps it (float16 heights) with float32 heights again."""
    return dataclasses.replace(
        stored,
        height=stored.height.astype(np.float32),
        next_height=stored.next_height.astype(np.float32),
    )


def _item(stored: Transition) -> dict[str, Any]:
    """A stored transition as the plain dict of `PrioritizedReplay.state_dict`."""
    a = stored.action
    return {
        "color": stored.color,
        "height": stored.height,
        "action": (a.kind, a.rotation, a.row, a.col),
        "reward": stored.reward,
        "next_color": stored.next_color,
        "next_height": stored.next_height,
        "done": stored.done,
        "success": stored.success,
    }


def _frozen(array: np.ndarray) -> np.ndarray:
    """The array, marked read-only so sampled transitions cannot corrupt the memory."""
    array.flags.writeable = False
    return array


def beta_at(progress: float, beta_start: float) -> float:
    """Importance-sampling exponent at training progress in [0, 1]: linear beta_start -> 1."""
    fraction = min(max(progress, 0.0), 1.0)
    return beta_start + (1.0 - beta_start) * fraction


class PrioritizedReplay:
    """Ring-buffer replay memory with proportional stochastic prioritization.

    Args:
        capacity: Maximum number of transitions; the oldest is overwritten beyond it.
        alpha: Prioritization exponent (0 uniform, 1 fully proportional).
        eps: Added to |TD error| so that no transition has zero priority.
        seed: Seed of the memory's own random generator (sampling is reproducible
            and its state is part of `state_dict`).
    """

    def __init__(self, capacity: int, alpha: float, eps: float, seed: int) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be at least 1, got {capacity}")
        if alpha < 0.0:
            raise ValueError(f"replay alpha must be >= 0, got {alpha}")
        if eps <= 0.0:
            raise ValueError(f"replay eps must be > 0 (it keeps priorities positive), got {eps}")
        self.capacity = capacity
        self.alpha = alpha
        self.eps = eps
        # Stored transitions hold read-only arrays and float16 heights (`_compact`).
        self._items: list[Transition | None] = [None] * capacity
        self._priorities = np.zeros(capacity, dtype=np.float64)
        # The stored labels of `train.replay_targets = "stored"`: NaN where none, with the
        # update iteration that computed each (-1 where none).
        self._labels = np.full(capacity, np.nan, dtype=np.float64)
        self._label_iterations = np.full(capacity, -1, dtype=np.int64)
        self._size = 0
        self._position = 0
        self._added = 0
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self._size

    @property
    def priorities(self) -> np.ndarray:
        """(N,) float64 copy of the stored priorities p_i = |delta_i| + eps, by slot."""
        return self._priorities[: self._size].copy()

    def probabilities(self) -> np.ndarray:
        """(N,) float64 sampling probabilities P(i) = p_i^alpha / sum_j p_j^alpha, by slot."""
        scaled = self._priorities[: self._size] ** self.alpha
        return scaled / scaled.sum()

    def add(
        self,
        transition: Transition,
        priority: float | None = None,
        label: float | None = None,
        iteration: int = -1,
    ) -> int:
        """Store a transition; returns its slot.

        Args:
            transition: The experience to keep.
            priority: Its |TD error| when known (eps is added); None gives it the
                largest priority in memory, so it is replayed soon (1 + eps when empty).
            label: The target it was just trained toward, kept for stored-target replay;
                None keeps none.
            iteration: The learner update that computed `label`.
        """
        if priority is None:
            p = float(self._priorities[: self._size].max()) if self._size else 1.0 + self.eps
        else:
            p = abs(float(priority)) + self.eps
        slot = self._position
        self._items[slot] = self._compact(transition)
        self._priorities[slot] = p
        self._labels[slot] = np.nan if label is None else float(label)
        self._label_iterations[slot] = -1 if label is None else int(iteration)
        self._position = (self._position + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)
        self._added += 1
        return slot

    def sample(self, k: int, beta: float) -> tuple[np.ndarray, list[Transition], np.ndarray]:
        """Draw up to k distinct transitions with probability P(i).

        Args:
            k: Batch size; fewer are returned when the memory holds fewer.
            beta: Importance-sampling exponent in [0, 1].

        Returns:
            indices (n,) int64 slots (for `update_priorities`), the n transitions
            (heights float32), and weights (n,) float32 `(N P(i))^-beta / max_j w_j`.
        """
        n = min(k, self._size)
        if n <= 0:
            return np.zeros(0, dtype=np.int64), [], np.zeros(0, dtype=np.float32)
        probs = self.probabilities()
        indices = self._rng.choice(self._size, size=n, replace=False, p=probs).astype(np.int64)
        # max_j w_j belongs to the least likely transition, so w_i = (P_min / P(i))^beta.
        weights = (probs[indices] / probs.min()) ** -beta
        transitions = [_restored(self._items[i]) for i in indices]  # type: ignore[arg-type]
        return indices, transitions, weights.astype(np.float32)

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """Set p_i = |td_error_i| + eps for the given slots (from `sample`)."""
        indices = np.asarray(indices, dtype=np.int64)
        errors = np.abs(np.asarray(td_errors, dtype=np.float64)).reshape(-1)
        if indices.shape != errors.shape:
            raise ValueError(f"{indices.size} indices but {errors.size} TD errors")
        if indices.size and (indices.min() < 0 or indices.max() >= self._size):
            raise IndexError(f"replay slot out of range 0..{self._size - 1}: {indices.tolist()}")
        self._priorities[indices] = errors + self.eps

    def labels(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The stored labels of the given slots (NaN where none) and the update iterations
        that computed them (-1 where none)."""
        indices = np.asarray(indices, dtype=np.int64)
        return self._labels[indices].copy(), self._label_iterations[indices].copy()

    def set_labels(self, indices: np.ndarray, labels: np.ndarray, iteration: int) -> None:
        """Keep new labels for the given slots, computed at update `iteration`."""
        indices = np.asarray(indices, dtype=np.int64)
        self._labels[indices] = np.asarray(labels, dtype=np.float64)
        self._label_iterations[indices] = int(iteration)

    def transition(self, index: int) -> Transition:
        """The transition stored in a slot (heights float32)."""
        if not 0 <= index < self._size:
            raise IndexError(f"replay slot {index} out of range 0..{self._size - 1}")
        return _restored(self._items[index])  # type: ignore[arg-type]

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue identically: items, priorities, stored labels and
        the iterations that computed them, position, RNG state, and `added`, the transitions
        ever added (which numbers each slot's item in the order of addition, for
        gsctl.train.replay_files).

        Items are plain dicts: `color`, `next_color` (H, W, 3) uint8, `height`,
        `next_height` (H, W) float16 metres, `action` (kind, rotation, row, col), `reward`,
        `done` and `success` (bool or None). Consecutive transitions share their state
        arrays (one's next_color and next_height are the next one's color and height).
        """
        return {
            "capacity": self.capacity,
            "alpha": self.alpha,
            "eps": self.eps,
            "items": [_item(item) for item in self._items[: self._size]],  # type: ignore[arg-type]
            "priorities": self._priorities[: self._size].copy(),
            "labels": self._labels[: self._size].copy(),
            "label_iterations": self._label_iterations[: self._size].copy(),
            "position": self._position,
            "added": self._added,
            "rng": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from `state_dict` output; the capacity must match this memory's."""
        if int(state["capacity"]) != self.capacity:
            raise ValueError(
                f"replay state has capacity {state['capacity']}, this memory {self.capacity}"
            )
        items = state["items"]
        priorities = np.asarray(state["priorities"], dtype=np.float64)
        if len(items) != priorities.size or len(items) > self.capacity:
            raise ValueError(f"replay state holds {len(items)} items, {priorities.size} priorities")
        self.alpha = float(state["alpha"])
        self.eps = float(state["eps"])
        self._items = [None] * self.capacity
        # Rebuilding keeps shared arrays shared: one source object becomes one copy.
        rebuilt: dict[int, np.ndarray] = {}

        def array(source: Any, dtype: type) -> np.ndarray:
            if id(source) not in rebuilt:
                rebuilt[id(source)] = _frozen(np.array(source, dtype=dtype))
            return rebuilt[id(source)]

        for slot, d in enumerate(items):
            self._items[slot] = Transition(
                color=array(d["color"], np.uint8),
                height=array(d["height"], HEIGHT_STORAGE_DTYPE),
                action=Action(*(int(v) for v in d["action"])),
                reward=float(d["reward"]),
                next_color=array(d["next_color"], np.uint8),
                next_height=array(d["next_height"], HEIGHT_STORAGE_DTYPE),
                done=bool(d["done"]),
                success=None if d["success"] is None else bool(d["success"]),
            )
        self._priorities = np.zeros(self.capacity, dtype=np.float64)
        self._priorities[: len(items)] = priorities
        # A state saved before labels existed has none: they are computed when needed.
        self._labels = np.full(self.capacity, np.nan, dtype=np.float64)
        self._label_iterations = np.full(self.capacity, -1, dtype=np.int64)
        if state.get("labels") is not None:
            self._labels[: len(items)] = np.asarray(state["labels"], dtype=np.float64)
            self._label_iterations[: len(items)] = np.asarray(
                state["label_iterations"], dtype=np.int64
            )
        self._size = len(items)
        self._position = int(state["position"]) % self.capacity
        # A state saved before `added` existed numbers its items from 0.
        self._added = int(state.get("added", len(items)))
        self._rng = np.random.default_rng()
        self._rng.bit_generator.state = state["rng"]

    def _compact(self, t: Transition) -> Transition:
        """The stored form of t; shares arrays with the previous transition when t continues it."""
        color = np.asarray(t.color, dtype=np.uint8)
        height = np.asarray(t.height).astype(HEIGHT_STORAGE_DTYPE)
        previous = self._items[(self._position - 1) % self.capacity] if self._size else None
        if (
            previous is not None
            and np.array_equal(color, previous.next_color)
            and np.array_equal(height, previous.next_height)
        ):
            color, height = previous.next_color, previous.next_height
        else:
            color, height = _frozen(color.copy()), _frozen(height)
        return Transition(
            color=color,
            height=height,
            action=t.action,
            reward=float(t.reward),
            next_color=_frozen(np.array(t.next_color, dtype=np.uint8)),
            next_height=_frozen(np.asarray(t.next_height).astype(HEIGHT_STORAGE_DTYPE)),
            done=bool(t.done),
            success=None if t.success is None else bool(t.success),
        )
