"""What an artefact (a policy, a report, a benchmark table) was made from and where: the checkout's revision and
the machine's description, written the same way by every process that records them."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

from kurl_msgs.paths import REPO_ROOT


def source_revision(*, short: bool = False, dirty_paths: tuple[str, ...] = ()) -> str:
    """The checkout's git revision ("unknown" outside a git checkout), "+dirty" when a file under `dirty_paths` has
    local changes: what an artefact (a policy, a report, a benchmark table) was made from."""
    try:
        rev = subprocess.run(["git", "rev-parse", *(["--short"] if short else []), "HEAD"], cwd=REPO_ROOT,
                             capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
        dirty = dirty_paths and subprocess.run(["git", "status", "--porcelain", "--", *dirty_paths], cwd=REPO_ROOT,
                                               capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def cpu_model() -> str:
    """The processor's name ("AMD EPYC", ...): timings of two runs compare only on the same one."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


# the environment that picks numpy's and PyTorch's SIMD kernels (the justfile sets both; docs/reproducibility.md)
KERNEL_SETTINGS = ("NPY_DISABLE_CPU_FEATURES", "ATEN_CPU_CAPABILITY")


def simd_levels() -> dict[str, str]:
    """The instruction sets numpy's and OpenCV's kernels run on here, and PyTorch's where this process imported it,
    which each picks at run time from the CPU (and `just` holds to AVX2): their results round by them, so hashes of
    runs (and a figure's last digits) compare only between machines where these agree (docs/reproducibility.md)."""
    levels = {}
    try:
        from numpy._core import _multiarray_umath as umath  # where numpy.show_runtime reads them

        dispatched = [name for name in umath.__cpu_dispatch__ if umath.__cpu_features__.get(name)]
        levels["numpy"] = " ".join([*umath.__cpu_baseline__, *dispatched])
    except (ImportError, AttributeError):
        levels["numpy"] = "unknown"
    try:
        import cv2  # the simulator's; this package does not need it

        # "*AVX2" is dispatched at run time, "AVX2?" is not available (or switched off) here
        levels["opencv"] = " ".join(f.lstrip("*") for f in cv2.getCPUFeaturesLine().split() if not f.endswith("?"))
    except (ImportError, AttributeError):
        levels["opencv"] = "unknown"
    torch = sys.modules.get("torch")  # not imported for this: the simulator and the controller never load it
    if torch is not None:
        levels["torch"] = torch.backends.cpu.get_cpu_capability()
    return levels


def machine_description() -> dict[str, object]:
    """The machine a run measured: platform, processor, CPU count, Python version, and the SIMD levels its numeric
    libraries run on."""
    return {"platform": platform.platform(), "cpu": cpu_model(), "cpus": os.cpu_count(),
            "python": platform.python_version(), "simd": simd_levels()}  # fmt: skip
