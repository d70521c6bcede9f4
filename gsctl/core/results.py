"""Crash-safe result files: atomic writes, appended CSV logs, and run.json.

Every file a run leaves behind is either complete or absent: whole files are
written to a temporary name in the same folder and renamed over the target
(`os.replace` is atomic on POSIX), and CSV logs are appended one flushed row
at a time, so a killed run leaves at most a partial trailing line, which
`CsvLog` drops when it reopens the file.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from gsctl.core.config import legacy_rules
from gsctl.core.errors import GsctlError


def _read_umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


_FILE_MODE = 0o666 & ~_read_umask()
"""What a plain `open` gives a new file; read once at import, as the umask is process-wide."""


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        # mkstemp makes owner-only files; results are ordinary files for the user to share.
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write `text` (UTF-8) atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_with(path: Path, writer: Callable[[Path], None]) -> None:
    """Let `writer(tmp_path)` produce a file (cv2.imwrite, torch.save), then rename it to `path`.

    The temporary name keeps the target's suffix so writers that pick a format
    from the extension (OpenCV) still do.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        writer(Path(tmp))
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _format(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        if value != value:  # NaN: an undefined metric is an empty cell
            return ""
        return f"{value:.6g}"
    return str(value)


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> None:
    """Write a whole CSV file atomically; missing keys are empty cells."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_format(row.get(c)) for c in columns])
    atomic_write_text(path, buffer.getvalue())


def read_csv(path: Path) -> list[dict[str, str]]:
    """All complete rows of a CSV file as dicts of strings."""
    with open(path, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


class CsvLog:
    """An append-only CSV log, one flushed row per `write`.

    Opening an existing log checks its header and drops a partial trailing line
    (left by a killed process); a log whose header is a prefix of `columns` (written
    before columns were added at the end) is rewritten with them, empty. `keep`
    (optional) filters the existing rows on open, e.g. to drop the rows of an episode
    that a resumed run will redo.
    """

    def __init__(
        self,
        path: Path,
        columns: Sequence[str],
        keep: Callable[[dict[str, str]], bool] | None = None,
    ) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        if self.path.exists():
            self._repair(keep)
        else:
            write_csv(self.path, self.columns, [])
        self._handle = open(self.path, "a", newline="", encoding="utf-8")  # noqa: SIM115
        self._writer = csv.writer(self._handle, lineterminator="\n")

    def _repair(self, keep: Callable[[dict[str, str]], bool] | None) -> None:
        text = self.path.read_text(encoding="utf-8")
        lines = text.split("\n")
        complete = lines[:-1] if not text.endswith("\n") else lines
        reader = csv.reader(line for line in complete if line)
        header = next(reader, None)
        # A log written before columns were added at the end gets them, empty.
        if header is None or header != self.columns[: len(header)]:
            raise GsctlError(f"{self.path}: unexpected columns {header}; expected {self.columns}")
        rows = [dict(zip(header, r, strict=False)) for r in reader if len(r) == len(header)]
        if keep is not None:
            rows = [r for r in rows if keep(r)]
        write_csv(self.path, self.columns, rows)

    def write(self, row: Mapping[str, Any]) -> None:
        """Append one row and flush it to the operating system."""
        self._writer.writerow([_format(row.get(c)) for c in self.columns])
        self._handle.flush()

    def close(self) -> None:
        """Close the file."""
        self._handle.close()

    def __enter__(self) -> CsvLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_run_json(
    folder: Path,
    *,
    command: str,
    policy: str,
    checkpoint: str,
    rules: str,
    feed: str,
    episodes: int,
    first_seed: int | None,
    protocol: Mapping[str, Any],
    extra: Mapping[str, Any] | None = None,
    settings: Sequence[str] = (),
) -> Path:
    """Write `folder/run.json`, what an evaluation was made with (docs/formats.md).

    Args:
        folder: the evaluation's output folder.
        command: the command line that ran it.
        policy: 'learned', 'heuristic' or 'random'.
        checkpoint: the checkpoint evaluated ('' for the floors).
        rules: the canonical spec of the evaluation rules that acted.
        feed: how the scenes' objects entered the cell ("drop" or "belt").
        episodes: episodes run.
        first_seed: the seed of the first episode (None without episodes).
        protocol: the evaluation config section, less its episodes and seed.
        extra: further keys, after those (e.g. `train_episodes` in a compare's folders).
        settings: the `--set section.field=value` overrides of the evaluated configuration.

    Returns:
        The file's path.
    """
    info = {
        "command": command,
        "policy": policy,
        "checkpoint": checkpoint,
        "rules": rules,
        "feed": feed,
        "episodes": episodes,
        "seed_of_first_episode": first_seed,
        "eval": dict(protocol),
        "settings": list(settings),
        **(extra or {}),
    }
    path = Path(folder) / "run.json"
    atomic_write_text(path, json.dumps(info, indent=2) + "\n")
    return path


def read_run_json(folder: Path) -> dict[str, Any]:
    """The run.json of an evaluation folder, with `rules` filled in for files written by
    gsctl 0.1 (from their separate rule fields).

    Raises:
        GsctlError: no run.json, or not JSON.
    """
    path = Path(folder) / "run.json"
    try:
        info = json.loads(path.read_text())
    except OSError:
        raise GsctlError(f"{path}: not found (expected an eval or test-clutter folder)") from None
    except ValueError as exc:
        raise GsctlError(f"{path}: not JSON ({exc})") from None
    if "rules" not in info:
        info["rules"] = legacy_rules(info.get("eval", {}))
    return info
