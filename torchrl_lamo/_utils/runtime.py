"""What a result depends on (library versions, hardware), device choice and CPU thread settings."""

from __future__ import annotations

import contextlib
import os
import platform
from collections.abc import Iterator
from typing import Any

__all__ = ["versions", "source_revision", "hardware", "resolve_device", "num_threads", "cuda_present"]

_PACKAGES = ("torch", "torchrl", "tensordict", "transformers", "peft", "gymnasium", "mujoco", "minari", "numpy",
             "torchrl_lamo")


def versions() -> dict[str, str | None]:
    """Versions of Python and of the libraries a result depends on (``None``: not installed)."""
    import importlib.metadata as md

    out: dict[str, str | None] = {"python": platform.python_version()}
    for pkg in _PACKAGES:
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def source_revision(root=None) -> dict[str, Any] | None:
    """The git commit of the checkout this package is imported from, and whether its code differs
    from that commit (``dirty``: an uncommitted change under ``torchrl_lamo/`` or ``examples/``, new
    files included); ``None`` for an installed copy outside a checkout (its version says what ran), or when
    git is absent or slow. A version number alone cannot tell two commits of a checkout apart.
    ``root``: the checkout to read (default: the one holding this package)."""
    import subprocess
    from pathlib import Path

    root = Path(root) if root is not None else Path(__file__).resolve().parents[2]
    if not (root / ".git").exists() or not (root / "torchrl_lamo").is_dir():
        return None

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        changed = git("status", "--porcelain", "--", "torchrl_lamo", "examples")  # new files count too
    except (OSError, subprocess.SubprocessError):
        return None
    return {"git_commit": commit, "dirty": bool(changed), "checkout": str(root)}


def hardware() -> dict[str, Any]:
    import torch

    # The CPU model and the kernel set torch picked (AVX2, AVX512, ...): fp32 results differ in their
    # last bits between kernel sets, and over a long RL run so do scores.
    info: dict[str, Any] = {"platform": platform.platform(), "cpu_model": _cpu_model(), "cpu_count": os.cpu_count(),
                            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                            "torch_threads": torch.get_num_threads()}
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(0)
    return info


def _cpu_model() -> str | None:
    """The CPU's model name (Linux: /proc/cpuinfo), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def resolve_device(name: str | None):
    """``"auto"`` -> CUDA when available, else CPU; a clear error for an absent CUDA."""
    import torch

    if name in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available on this machine; use --device cpu (or auto).")
    return dev


@contextlib.contextmanager
def num_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``torch.set_num_threads(n)`` (``None``: unchanged), then restore."""
    import torch

    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def cuda_present() -> bool:
    """Whether an NVIDIA GPU is visible, without importing torch (the examples' default preset
    is chosen before torch loads, so that ``--help`` is fast); torch has the last word on use."""
    if os.environ.get("CUDA_VISIBLE_DEVICES", None) in ("", "-1"):
        return False
    return os.path.exists("/proc/driver/nvidia/version") or os.path.exists("/dev/nvidiactl")
