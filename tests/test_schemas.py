"""The CSV schemas: each file kind's columns in one place, the contracts first."""

from gsctl.core import schemas
from gsctl.loop.rollout import step_fields


def test_both_steps_files_carry_every_shared_step_field():
    for columns in (schemas.TRAIN_STEP_COLUMNS, schemas.EVAL_STEP_COLUMNS):
        assert set(schemas.STEP_FIELDS) <= set(columns)
        assert len(set(columns)) == len(columns)


def test_the_step_fields_are_what_the_episode_loop_makes():
    from gsctl.agents.policy import Decision
    from gsctl.core.actions import GRASP, Action, Outcome
    from gsctl.loop.rollout import Step

    decision = Decision(Action(GRASP, 1, 2, 3), 0.5, False)
    outcome = Outcome(GRASP, grasped=True, placed=True, changed=True)
    step = Step(0, {}, decision, 1.0, {}, False, False, {"target": "cube"}, outcome, 4)
    fields = step_fields(step)
    assert tuple(fields) == schemas.STEP_FIELDS
    assert (fields["outcome"], fields["target"], fields["objects_before"]) == ("placed", "cube", 4)


def test_every_schema_is_a_tuple_of_distinct_names():
    tuples = {name: value for name, value in vars(schemas).items() if name.endswith("_COLUMNS")}
    assert len(tuples) >= 9
    for name, columns in tuples.items():
        assert isinstance(columns, tuple) and len(set(columns)) == len(columns), name
