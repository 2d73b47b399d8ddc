"""The memory a process may still take, from /proc/meminfo and its control group."""

from __future__ import annotations

from pathlib import Path

from viewfinder.service.search.memory import available_memory


def _files(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="ascii")
    return root


MEMINFO = "MemTotal:       8000000 kB\nMemFree:         100000 kB\nMemAvailable:   2048 kB\n"


def test_the_machines_available_memory_without_a_cgroup_limit(tmp_path: Path) -> None:
    meminfo = _files(tmp_path, {"meminfo": MEMINFO}) / "meminfo"
    assert available_memory(meminfo, tmp_path / "none") == 2048 * 1024
    unlimited_v2 = _files(tmp_path / "v2", {"memory.max": "max\n", "memory.current": "5\n"})
    assert available_memory(meminfo, unlimited_v2) == 2048 * 1024
    unlimited_v1 = _files(
        tmp_path / "v1",
        {
            "memory/memory.limit_in_bytes": "9223372036854771712\n",
            "memory/memory.usage_in_bytes": "5\n",
        },
    )
    assert available_memory(meminfo, unlimited_v1) == 2048 * 1024


def test_a_cgroup_limit_below_the_machines_memory_is_what_is_left(tmp_path: Path) -> None:
    meminfo = _files(tmp_path, {"meminfo": MEMINFO}) / "meminfo"
    v2 = _files(tmp_path / "v2", {"memory.max": "1000000\n", "memory.current": "250000\n"})
    assert available_memory(meminfo, v2) == 750_000
    v1 = _files(
        tmp_path / "v1",
        {"memory/memory.limit_in_bytes": "600000\n", "memory/memory.usage_in_bytes": "700000\n"},
    )
    assert available_memory(meminfo, v1) == 0  # over its limit already


def test_nothing_known_is_none(tmp_path: Path) -> None:
    assert available_memory(tmp_path / "missing", tmp_path / "missing") is None
    garbled = _files(tmp_path, {"meminfo": "MemAvailable: lots\n"}) / "meminfo"
    assert available_memory(garbled, tmp_path / "missing") is None
