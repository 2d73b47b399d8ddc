"""The memory a process may still take: `available_memory`, for deciding whether something
large (the inverted file held in memory, `storage.resident_postings`, and the keypoints
and codes beside it, `storage.resident_features`) fits before loading it, rather than
being killed for it.

The figure is the smaller of the machine's available memory (`MemAvailable` of
`/proc/meminfo`: free memory plus what the kernel can reclaim, Linux ≥ 3.14) and what the
process's control group still allows (cgroup v2 `memory.max − memory.current`, or v1
`memory.limit_in_bytes − memory.usage_in_bytes`), which is what a container's memory limit
sets. Where neither can be read (another system), it is None: nothing is known.
"""

from __future__ import annotations

from pathlib import Path

#: Where Linux publishes the figures read.
PROC_MEMINFO = Path("/proc/meminfo")
CGROUP_ROOT = Path("/sys/fs/cgroup")


def available_memory(meminfo: Path = PROC_MEMINFO, cgroup: Path = CGROUP_ROOT) -> int | None:
    """Bytes this process may still allocate, as far as the system says (see the module
    docstring); None when it says nothing."""
    figures = [f for f in (_meminfo_available(meminfo), _cgroup_headroom(cgroup)) if f is not None]
    return min(figures) if figures else None


def _meminfo_available(path: Path) -> int | None:
    try:
        text = path.read_text(encoding="ascii", errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        name, _, value = line.partition(":")
        if name.strip() == "MemAvailable":
            parts = value.split()
            if parts and parts[0].isdigit():
                unit = parts[1].lower() if len(parts) > 1 else "b"
                return int(parts[0]) * (1024 if unit == "kb" else 1)
    return None


def _cgroup_headroom(root: Path) -> int | None:
    """The control group's limit less its usage: v2 files at `root`, v1 ones under
    `root/memory`; None without a limit (v2 `max`, or v1's near-2⁶³ figure) or files."""
    for limit_file, usage_file in (
        (root / "memory.max", root / "memory.current"),
        (root / "memory" / "memory.limit_in_bytes", root / "memory" / "memory.usage_in_bytes"),
    ):
        limit, usage = _read_int(limit_file), _read_int(usage_file)
        if limit is None or usage is None:
            continue
        if limit >= 1 << 60:  # v1's "no limit"
            return None
        return max(limit - usage, 0)
    return None


def _read_int(path: Path) -> int | None:
    """The integer a cgroup file holds; None when it is missing, unreadable or `max`."""
    try:
        text = path.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError):
        return None
    return int(text) if text.isdigit() else None
