"""This host: the CPUs this process may use, and one description of the machine.

`machine` reads the machine once per call; training cards record it as a table
(`machine_card`) and the benchmark as one line (`machine_line`), two views of the
same fields. Torch is imported only by those two views, so that the layers that run
without torch can use `usable_cpus`.
"""

from __future__ import annotations

import os
import platform
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

CPUINFO = Path("/proc/cpuinfo")
"""Where Linux names the CPU model."""


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class Machine:
    """What this host is, as far as a measurement or a trained policy depends on it."""

    cpu: str
    """The CPU model (/proc/cpuinfo's model name, else what `platform` reports)."""
    cores: int | None
    """The machine's CPU count (`os.cpu_count()`, None where unknown)."""
    usable: int
    """CPUs this process may run on (`usable_cpus`)."""
    system: str
    """Operating system (`platform.system()`)."""
    arch: str
    """Processor architecture (`platform.machine()`)."""


def machine() -> Machine:
    """This host's CPU model, core counts and operating system."""
    cpu = platform.processor() or platform.machine()
    try:
        found = re.search(r"^model name\s*:\s*(.+)$", CPUINFO.read_text(), re.MULTILINE)
        if found:
            cpu = found.group(1).strip()
    except OSError:
        pass
    return Machine(
        cpu=cpu,
        cores=os.cpu_count(),
        usable=usable_cpus(),
        system=platform.system(),
        arch=platform.machine(),
    )


def machine_card() -> dict[str, Any]:
    """The machine as a training card records it: cores, CPU model and torch's threads in
    this process."""
    import torch

    found = machine()
    return {"cores": found.cores, "cpu": found.cpu, "torch_threads": torch.get_num_threads()}


def machine_line(device: torch.device) -> str:
    """One line naming the CPU (and GPU), the usable cores and the torch build."""
    import torch

    found = machine()
    line = f"{found.cpu}, {found.usable} cores, {found.system} {found.arch}"
    if device.type == "cuda":
        line += f", {torch.cuda.get_device_name(device)}"
    return f"{line}, torch {torch.__version__}"
