"""Crash-safe files: atomic writes and appended CSV logs."""

import pytest

from gsctl.core.results import CsvLog, atomic_write_text, atomic_write_with, read_csv, write_csv
from gsctl.train.checkpoints import CheckpointError, load_checkpoint


def test_atomic_write_leaves_no_temporary_files(tmp_path):
    target = tmp_path / "a" / "file.txt"
    atomic_write_text(target, "hello")
    atomic_write_text(target, "again")
    assert target.read_text() == "again"
    assert [p.name for p in target.parent.iterdir()] == ["file.txt"]


def test_atomic_files_get_the_permissions_of_a_plain_open(tmp_path):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    atomic = tmp_path / "atomic.txt"
    atomic_write_text(atomic, "x")
    written = tmp_path / "written.bin"
    atomic_write_with(written, lambda tmp: tmp.write_bytes(b"x"))
    mode = plain.stat().st_mode & 0o777
    assert atomic.stat().st_mode & 0o777 == mode
    assert written.stat().st_mode & 0o777 == mode


def test_csv_formats_bools_nan_and_missing_as_documented(tmp_path):
    path = tmp_path / "t.csv"
    write_csv(path, ["a", "b", "c", "d"], [{"a": True, "b": float("nan"), "c": 0.25}])
    assert path.read_text() == "a,b,c,d\n1,,0.25,\n"


def test_csv_log_drops_a_partial_line_and_filtered_rows_on_reopen(tmp_path):
    path = tmp_path / "steps.csv"
    with CsvLog(path, ["episode", "step"]) as log:
        for episode in range(3):
            log.write({"episode": episode, "step": 0})
    with open(path, "a") as handle:
        handle.write("3,")  # a killed writer's partial line
    with CsvLog(path, ["episode", "step"], keep=lambda r: int(r["episode"]) < 2) as log:
        log.write({"episode": 2, "step": 0})
    assert [(r["episode"], r["step"]) for r in read_csv(path)] == [
        ("0", "0"),
        ("1", "0"),
        ("2", "0"),
    ]


def test_csv_log_refuses_a_file_with_other_columns(tmp_path):
    path = tmp_path / "x.csv"
    write_csv(path, ["other"], [])
    with pytest.raises(ValueError, match="unexpected columns"):
        CsvLog(path, ["episode"])


def test_load_checkpoint_refuses_missing_and_foreign_files(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "none.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(junk)
    import torch

    other = tmp_path / "other.pt"
    torch.save({"weights": 1}, other)
    with pytest.raises(CheckpointError, match="not a gsctl checkpoint"):
        load_checkpoint(other)
