"""Training actors and evaluation workers on a Ray cluster of two nodes, made in-process."""

from __future__ import annotations

import pytest
import ray

from gsctl.core.presets import smoke
from gsctl.core.results import read_csv
from gsctl.eval.evaluation import PolicySpec, evaluate, plan_jobs
from gsctl.train.training import Trainer

pytestmark = pytest.mark.slow  # starts two Ray nodes, trains and plays episodes


@pytest.fixture(scope="module")
def two_nodes():
    """A Ray cluster of a head node and one more, one CPU each; (address, node ids)."""
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    ray.init(address=cluster.address, log_to_driver=False)
    try:
        cluster.wait_for_nodes()
        nodes = {node["NodeID"][:12] for node in ray.nodes() if node["Alive"]}
        assert len(nodes) == 2
        yield cluster.address, nodes
    finally:
        ray.shutdown()
        cluster.shutdown()


def test_actors_on_both_nodes_train_every_episode_once(tmp_path, two_nodes):
    address, nodes = two_nodes
    episodes = 6
    config = smoke().with_overrides(train={"episodes": episodes, "actors": 2})
    assert Trainer(config, tmp_path / "run").run(address=address) == episodes
    rows = read_csv(tmp_path / "run" / "episodes.csv")
    assert [int(r["episode"]) for r in rows] == list(range(episodes))
    # One actor per one-CPU node: each node played episodes, and the rows name only them.
    assert {r["node"] for r in rows} == nodes
    steps = read_csv(tmp_path / "run" / "steps.csv")
    assert len(steps) == sum(int(r["actions"]) for r in rows)


def test_evaluation_workers_on_both_nodes_return_every_row(two_nodes):
    address, nodes = two_nodes
    spec = PolicySpec("random", smoke())
    jobs = plan_jobs(["min"], [], 6, 7)
    rows = evaluate(spec, jobs, workers=2, address=address)
    assert [(r["category"], r["episode"]) for r in rows] == [("min", i) for i in range(6)]
    assert {r["node"] for r in rows} == nodes
    alone = evaluate(spec, jobs, workers=1)
    drop = ("wall_s", "node", "steps")
    # The same episodes as in one process (repr: NaN rates compare equal).
    assert repr([{k: v for k, v in r.items() if k not in drop} for r in rows]) == repr(
        [{k: v for k, v in r.items() if k not in drop} for r in alone]
    )
