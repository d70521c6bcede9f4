"""How the long commands say where their work stands."""

from __future__ import annotations

from collections.abc import Callable

ProgressHook = Callable[[str, int, int, str], None]
"""`progress(task, done, total, note)`, how the long commands (bench, compare, pretrain)
say where a long part of their work stands: called with what is done when a task starts
(0, or what a continued run already has) and after each finished unit, `note` saying in a
few words how that unit went. Where a caller passes one, it replaces the per-unit lines of
the command's `log` (a terminal shows a progress bar instead)."""
