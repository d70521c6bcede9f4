"""Run folders and crash-safe files: atomic writes, appended CSV logs, checkpoints.

Every file a run leaves behind is either complete or absent: whole files are
written to a temporary name in the same folder and renamed over the target
(`os.replace` is atomic on POSIX), and CSV logs are appended one flushed row
at a time, so a killed run leaves at most a partial trailing line, which
`CsvLog` drops when it reopens the file.
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from gsctl.errors import GsctlError

CHECKPOINT_FORMAT = "gsctl-checkpoint"
"""Value of the `format` key of every gsctl checkpoint."""
CHECKPOINT_VERSION = 1
"""Checkpoint layout version; bumped when the layout changes incompatibly."""


class CheckpointError(GsctlError):
    """A checkpoint file that is missing, unreadable or not a usable gsctl checkpoint."""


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
    (left by a killed process). `keep` (optional) filters the existing rows on
    open, e.g. to drop the rows of an episode that a resumed run will redo.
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
        if header != self.columns:
            raise ValueError(f"{self.path}: unexpected columns {header}; expected {self.columns}")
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


def save_torch(obj: Any, path: Path) -> None:
    """torch.save `obj` atomically."""
    import torch

    atomic_write_with(path, lambda tmp: torch.save(obj, tmp))


def load_checkpoint(path: Path, map_location: str = "cpu") -> dict[str, Any]:
    """Load and validate a gsctl checkpoint.

    Returns:
        The checkpoint dict with at least `format`, `version`, `config` and `model`.

    Raises:
        CheckpointError: missing file, unreadable file, or not a gsctl checkpoint.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        # weights_only: a checkpoint is plain data; never run code from a downloaded file.
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # any unpickling failure means the file is unusable
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a gsctl checkpoint (no format '{CHECKPOINT_FORMAT}')")
    if data.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {data.get('version')} is not supported "
            f"(expected {CHECKPOINT_VERSION})"
        )
    for key in ("config", "model"):
        if key not in data:
            raise CheckpointError(f"{path}: checkpoint has no '{key}' entry")
    return data
